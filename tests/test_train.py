"""train.py under Hydra: configs compose, logs are written and readable, bad configs exit clearly,
an interrupted run resumes to the same metrics, and checkpoints load safely."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from torch_aitl.config import ConfigError, validate
from torch_aitl.experiment import build_experiment
from torch_aitl.app.checkpoints import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}  # small tensors: one thread, robust to shared cores
TINY = ["steps=4", "runs=2", "logging.progress=false", "learner.init.method=gradient", "learner.init.iters=10"]
REQUIRED = ["teacher", "run", "step", "task", "lambda_dist", "mu_dist_T4", "mu_dist_T7", "mu_gap_grass", "mu_gap_HOV", "value_gap"]


def _compose(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=overrides)


def _train(tmp_path, *overrides, check=True, **kw):
    cmd = [sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={tmp_path}", *overrides]
    return subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, check=check, timeout=600, env=ENV, **kw)


@pytest.mark.parametrize("teacher", ["assistive", "agnostic", "synthetic", "blackbox"])
def test_every_teacher_option_composes_validates_and_instantiates(teacher):
    cfg = _compose([f"teacher={teacher}", *TINY])
    validate(cfg)
    exp = build_experiment(cfg)
    assert exp.teacher.name == teacher
    exp.step()


def test_agnostic_option_sets_the_inv_sqrt_schedule():
    assert _compose(["teacher=agnostic"]).learner.schedule == "inv_sqrt"
    assert _compose(["teacher=assistive"]).learner.schedule == "constant"
    assert _compose(["teacher=agnostic", "learner.schedule=constant"]).learner.schedule == "constant"


def test_paper_experiment_config_composes():
    cfg = _compose(["experiment=paper"])
    assert cfg.runs == 30 and cfg.steps == 300


@pytest.mark.parametrize(
    "override, key",
    [("steps=0", "steps"), ("runs=0", "runs"), ("learner.eta=-1", "learner.eta"), ("init_tasks=[0,8]", "init_tasks"),
     ("env.gamma=1.5", "env.gamma"), ("teacher.demos_per_start=0;teacher.include_expected=false", "teacher.demos_per_start"),
     ("steps=abc", "steps"), ("learner.schedule=cosine", "learner.schedule"), ("expert.kind=mystic", "expert.kind"),
     ("learner.eta=fast", "learner.eta"), ("logging.flush_every=often", "logging.flush_every"),
     ("logging.tensorboard=maybe", "logging.tensorboard"), ("runs=2.5", "runs"), ("env.slip=2", "env.slip")],
)
def test_bad_configs_are_rejected_naming_the_key(override, key):
    cfg = _compose(override.split(";"))
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(cfg)


def test_tiny_train_writes_event_files_and_metrics(tmp_path):
    _train(tmp_path, *TINY)
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert set(REQUIRED) <= set(rows[0])
    assert len(rows) == 2 * 5  # (runs) x (steps + 1)
    assert {int(r["step"]) for r in rows} == set(range(5))
    for name in ("convergence.png", "curriculum.png", "summary.json", "checkpoint.pt"):
        assert (tmp_path / name).stat().st_size > 0, name

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    tags = acc.Tags()
    assert {"metrics/lambda_dist", "metrics/mu_dist_T4", "metrics/value_gap", "metrics/delta", "metrics/beta",
            "curriculum/most_picked_task"} <= set(tags["scalars"])
    assert {"figures/convergence", "figures/curriculum"} <= set(tags["images"])
    lam = [e.value for e in acc.Scalars("metrics/lambda_dist")]
    csv_mean = [sum(float(r["lambda_dist"]) for r in rows if int(r["step"]) == t) / 2 for t in range(5)]
    assert lam == pytest.approx(csv_mean, rel=1e-6)
    assert any("config" in t for t in tags["tensors"])


@pytest.mark.parametrize(
    "override, needle",
    [("teacher=oracle", "teacher"), ("reward=foo", "reward"), ("steps=0", "steps"), ("learner.eta=-1", "learner.eta"), ("init_tasks=[0,9]", "init_tasks")],
)
def test_bad_configs_exit_nonzero_with_a_clear_message(tmp_path, override, needle):
    res = _train(tmp_path, override, "logging.progress=false", check=False)
    assert res.returncode != 0
    assert needle in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "metrics.csv").exists()


def _read(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_killed_run_resumes_to_identical_metrics(tmp_path):
    common = ["steps=150", "runs=8", "teacher=agnostic", "logging.progress=false", "logging.figures=false",
              "logging.flush_every=1", "logging.flush_seconds=0", "learner.init.method=gradient", "learner.init.iters=10"]
    full_dir, cut_dir = tmp_path / "full", tmp_path / "cut"
    full_dir.mkdir(), cut_dir.mkdir()
    _train(full_dir, *common)

    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={cut_dir}", *common],
                            cwd=cut_dir, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    ckpt = cut_dir / "checkpoint.pt"
    deadline = time.time() + 240
    while time.time() < deadline:
        if ckpt.exists():
            try:
                if load_checkpoint(str(ckpt))["step"] >= 10:
                    break
            except ValueError:
                pass  # being replaced right now
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err  # the shell's convention: a scheduler sees it failed
    assert out.strip().splitlines()[-1].startswith(f"outputs: {cut_dir}")
    assert not (cut_dir / "summary.json").exists()
    stopped = load_checkpoint(str(ckpt))["step"]
    assert 10 <= stopped < 150, "the run was not interrupted mid-way"
    assert "interrupted" in out
    partial = _read(cut_dir / "metrics.csv")
    assert max(int(r[2]) for r in partial[1:]) == stopped

    _train(cut_dir, f"resume={cut_dir}", "logging.progress=false")
    assert _read(cut_dir / "metrics.csv") == _read(full_dir / "metrics.csv")


def test_checkpoints_load_without_pickle_and_refuse_code(tmp_path):
    good = {"format": 1, "step": 3, "learner": {"lam": torch.zeros(2, 10)}, "teacher": {}, "run_ids": [0, 1],
            "config": "steps: 3", "rng": {"streams": [torch.Generator().get_state()], "torch": torch.get_rng_state()}}
    torch.save(good, tmp_path / "ok.pt")
    assert load_checkpoint(str(tmp_path / "ok.pt"))["step"] == 3

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned > " + str(tmp_path / "pwned"),))

    torch.save({"format": 1, "payload": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="not a valid torch-aitl checkpoint"):
        load_checkpoint(str(tmp_path / "evil.pt"))
    assert not (tmp_path / "pwned").exists()
    with pytest.raises(ValueError, match="no checkpoint"):
        load_checkpoint(str(tmp_path / "missing.pt"))


# ---------------------------------------------------------------------------- the figures


def _figure_requests(tmp_path):
    import numpy as np

    gen = np.random.default_rng(0)
    tables = {"assistive": {c: gen.random((6, 3)) + 0.01 for c in ("lambda_dist", "mu_dist_T4", "mu_gap_grass")}}
    tables["assistive"]["task"] = gen.integers(0, 8, (6, 3))
    return [{"kind": "convergence", "tables": tables, "mu_tasks": (4,), "features": ("grass",),
             "path": str(tmp_path / "convergence.png")},
            {"kind": "curriculum", "task_tables": {"assistive": tables["assistive"]["task"]}, "num_tasks": 8,
             "path": str(tmp_path / "curriculum.png")}]


def test_draw_writes_pngs_of_the_size_it_reports_and_refuses_an_unknown_kind(tmp_path):
    import struct

    from torch_aitl.app.plots import draw

    for r in _figure_requests(tmp_path):
        width, height = draw(r)
        head = Path(r["path"]).read_bytes()[:24]
        assert head[:8] == b"\x89PNG\r\n\x1a\n"
        assert struct.unpack(">II", head[16:24]) == (width, height)  # the IHDR chunk: what TensorBoard is told
    with pytest.raises(ValueError, match="figure kind"):
        draw({"kind": "histogram", "path": str(tmp_path / "x.png")})


def test_figure_titles_sit_where_matplotlibs_automatic_placement_puts_them(tmp_path):
    """The titles are placed at y=1.0 (which skips the automatic placement's layout pass): the
    figures are byte for byte those with the placement left automatic."""
    from torch_aitl.app.plots import convergence_figure, curriculum_figure, png_bytes

    conv, curr = _figure_requests(tmp_path)
    for make in (lambda: convergence_figure(conv["tables"], mu_tasks=conv["mu_tasks"], features=conv["features"]),
                 lambda: curriculum_figure(curr["task_tables"], num_tasks=curr["num_tasks"])):
        fixed, automatic = make(), make()
        for ax in automatic.axes:
            if ax.get_title():
                ax.set_title(ax.get_title(), y=None)  # None: placed automatically, clear of decorations
        assert png_bytes(fixed, dpi=60)[0] == png_bytes(automatic, dpi=60)[0]


def test_the_figure_workers_warm_up_leaves_the_figures_as_they_were(tmp_path):
    from torch_aitl.app.plots import draw, warm_up

    before = [Path(r["path"]).read_bytes() for r in _figure_requests(tmp_path) if draw(r)]
    warm_up()  # what the worker runs while the run teaches (matplotlib's public mathtext parser)
    after = [Path(r["path"]).read_bytes() for r in _figure_requests(tmp_path) if draw(r)]
    assert before == after and all(b[:8] == b"\x89PNG\r\n\x1a\n" for b in after)
