"""The teachers' comparison (torch_aitl/app/comparison.py): the needed-demonstrations rule against a slow loop, a
report from a sweep directory read back the slow way, refusal of unfinished jobs, the sweep's presets."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from torch_aitl.app.comparison import FRACTIONS, collect_jobs, comparison_report, label
from torch_aitl.app.report import demonstrations_needed
from torch_aitl.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def _needed_slow(curve, fraction):
    means = [sum(row) / len(row) for row in curve.tolist()]
    for t in range(len(means)):
        if all(m <= fraction * means[0] for m in means[t:]):
            return t
    return None


@pytest.mark.parametrize("seed", range(5))
def test_demonstrations_needed_is_the_first_step_from_which_the_mean_stays_below(seed):
    rng = np.random.default_rng(seed)
    curve = np.abs(rng.normal(size=(40, 3))).cumsum(0)[::-1] / 10 + rng.normal(scale=0.3, size=(40, 3))
    for f in (0.9, 0.5, 0.25, 0.1):
        assert demonstrations_needed(curve, f, stays=True) == _needed_slow(curve, f)
    swing = np.array([[1.0], [0.05], [2.0], [0.5]])  # dips below 10% at t=1, ends above it
    assert demonstrations_needed(swing, 0.1, stays=True) is None and demonstrations_needed(swing, 0.5, stays=True) == 3
    assert demonstrations_needed(swing, 0.1) == 1  # a first crossing counts the dip


def _job(root, name, teacher, table, steps, finished=True):
    job = root / name
    (job / ".hydra").mkdir(parents=True)
    cfg = {"steps": steps, "runs": table.shape[1], "teacher": teacher, "env": {"name": "car"}}
    (job / ".hydra" / "config.yaml").write_text(json.dumps(cfg))  # JSON is YAML
    with open(job / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["teacher", "run", "step", "task", "lambda_dist", "value_gap"])  # runner's column order
        for t in range(table.shape[0]):
            for r in range(table.shape[1]):
                w.writerow([teacher["name"], r, t, -1 if t == 0 else 0, table[t, r], table[t, r] / 10])
    if finished:
        (job / "summary.json").write_text(json.dumps({"finished": True, "steps": steps}))  # as runner.run writes it


def test_report_from_a_sweep_directory_matches_the_slow_reading(tmp_path):
    rng = np.random.default_rng(0)
    tables = {"0": rng.uniform(0.5, 1.0, size=(9, 4)).cumsum(0)[::-1], "1": rng.uniform(size=(9, 4))}
    _job(tmp_path, "0", {"name": "agnostic"}, tables["0"], 8)
    _job(tmp_path, "1", {"name": "assistive", "feedback": "rollouts", "rollouts": 16}, tables["1"], 8)
    report = comparison_report(str(tmp_path), scot=False)
    rows = report["teachers"]
    assert [r["label"] for r in rows] == ["agnostic", "assistive, limited feedback (rollouts=16)"]
    for row, key in zip(rows, ("0", "1")):
        tab = tables[key]
        for f in FRACTIONS:
            assert row["lambda_dist"]["needed"][str(f)] == _needed_slow(tab, f)
            assert row["value_gap"]["needed"][str(f)] == _needed_slow(tab / 10, f)
        assert row["lambda_dist"]["final"] == pytest.approx(tab[-1].mean())
    out = tmp_path / "teachers"
    assert (out / "teachers.png").stat().st_size > 0
    assert "| assistive, limited feedback (rollouts=16) | 4 x 8 |" in (out / "table.md").read_text()


def test_scot_is_reported_as_not_run_on_a_world_with_a_nonlinear_reward(tmp_path):
    _job(tmp_path, "0", {"name": "agnostic"}, np.ones((3, 2)), 2)
    cfg_path = tmp_path / "0" / ".hydra" / "config.yaml"
    cfg_path.write_text(cfg_path.read_text().replace('"name": "car"', '"name": "car_nonlinear"'))
    report = comparison_report(str(tmp_path))
    assert "linear in the features" in report["scot"]["skipped"]
    assert "Not run:" in (tmp_path / "teachers" / "table.md").read_text()


def test_unfinished_jobs_are_refused_by_name(tmp_path):
    _job(tmp_path, "0", {"name": "agnostic"}, np.ones((9, 2)), 8)
    _job(tmp_path, "1", {"name": "blackbox"}, np.ones((5, 2)), 8)  # stopped after 4 of 8 steps
    _job(tmp_path, "2", {"name": "curriculum"}, np.ones((9, 2)), 8, finished=False)
    with pytest.raises(ValueError, match="did not finish") as err:
        collect_jobs(str(tmp_path))
    assert str(tmp_path / "1") in str(err.value) and str(tmp_path / "2") in str(err.value)
    with pytest.raises(ValueError, match="no train.py job"):
        collect_jobs(str(tmp_path / "empty"))


def test_the_sweep_composes_one_config_per_teacher_with_the_limited_feedback_preset():
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        sweep = compose("config", overrides=["experiment=teachers"], return_hydra_config=True)
        names = str(sweep.hydra.sweeper.params.teacher).split(",")
        cfgs = [load_config(compose("config", overrides=["experiment=teachers", f"teacher={n}"])) for n in names]
    teachers = [(c.teacher.name, getattr(c.teacher, "feedback", None)) for c in cfgs]
    assert teachers == [("agnostic", None), ("blackbox", None), ("curriculum", None), ("assistive", "rollouts"),
                        ("assistive", "omniscient"), ("synthetic", None)]
    assert (cfgs[0].learner.schedule, cfgs[4].learner.schedule) == ("inv_sqrt", "constant")
    assert label({"name": "curriculum", "variant": "learner", "aggregate": "demo"}) == "curriculum (Cur-L, per demo)"


@pytest.mark.slow
def test_the_comparison_command_end_to_end(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "train.py", "-m", "experiment=teachers", "runs=2", "steps=3", "logging.progress=false",
           "logging.tensorboard=false", "logging.figures=false", f"hydra.sweep.dir={tmp_path}"]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads((tmp_path / "teachers" / "report.json").read_text())
    assert len(report["teachers"]) == 6 and report["scot"]["set_size"] >= 1
