"""The paper report: demonstrations-needed table and figures from a sweep directory."""

import csv
import json

import numpy as np
import pytest
from omegaconf import OmegaConf

from torch_aitl.app.report import UnfinishedJobs, curriculum_shares, demonstrations_needed, main, paper_report


def test_demonstrations_needed_uses_the_mean_over_runs():
    ld = np.array([[4.0, 2.0], [2.0, 2.0], [1.0, 0.5], [0.2, 0.4]])  # means 3, 2, 0.75, 0.3
    assert demonstrations_needed(ld, 0.5) == 2
    assert demonstrations_needed(ld, 0.1) == 3
    assert demonstrations_needed(ld, 0.01) is None


def test_curriculum_shares_skip_the_initial_row():
    tasks = np.array([[-1, -1], [7, 7], [6, 7], [6, 6]])
    assert curriculum_shares(tasks, slice(0, 1), num_tasks=8)[7] == 1.0
    sh = curriculum_shares(tasks, slice(None), num_tasks=8)
    assert sh[6] == 0.5 and sh[7] == 0.5 and sum(sh) == 1.0


def _fake_job(path, teacher, init, decay, task, *, finished=True):
    (path / ".hydra").mkdir(parents=True)
    if finished:
        (path / "summary.json").write_text(json.dumps({"finished": True, "steps": 10}))
    OmegaConf.save(OmegaConf.create({"teacher": {"name": teacher}, "init_tasks": init, "steps": 10, "runs": 2}),
                   path / ".hydra" / "config.yaml")
    with open(path / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["teacher", "run", "step", "task", "lambda_dist", "mu_dist_T4", "mu_dist_T7", "mu_gap_grass", "mu_gap_HOV", "value_gap"])
        for t in range(11):
            for r in range(2):
                d = 3.0 * decay**t
                w.writerow([teacher, r, t, -1 if t == 0 else task, d, d, d, d, d, d])


def test_paper_report_from_a_sweep_directory(tmp_path):
    _fake_job(tmp_path / "0", "assistive", [0, 1, 2, 3], 0.5, 6)
    _fake_job(tmp_path / "1", "agnostic", [0, 1, 2, 3], 0.97, 3)
    _fake_job(tmp_path / "2", "assistive", [0], 0.5, 7)
    rep = paper_report(str(tmp_path))
    assert rep["convergence"]["assistive"]["needed"]["0.1"] == 4  # 0.5^4 = 0.0625 <= 0.1
    assert rep["convergence"]["agnostic"]["needed"]["0.1"] is None
    assert rep["curriculum"]["T0"]["all"][7] == 1.0
    table = (tmp_path / "paper" / "table.md").read_text()
    assert "| agnostic | " in table and "> 10" in table
    for name in ("figure2.png", "figure3.png"):
        assert (tmp_path / "paper" / name).stat().st_size > 0
    assert json.loads((tmp_path / "paper" / "report.json").read_text())["curriculum"]["T0-T3"]["all"][6] == 1.0


def test_unfinished_jobs_are_refused_or_visibly_marked(tmp_path):
    _fake_job(tmp_path / "0", "assistive", [0, 1, 2, 3], 0.5, 6)
    _fake_job(tmp_path / "1", "agnostic", [0, 1, 2, 3], 0.97, 3, finished=False)
    with pytest.raises(UnfinishedJobs, match=r"1 job\(s\) did not finish.*1: no summary\.json"):
        paper_report(str(tmp_path))
    assert not (tmp_path / "paper" / "table.md").exists()
    assert main([str(tmp_path)]) == 1

    rep = paper_report(str(tmp_path), partial=True)
    assert "agnostic (UNFINISHED)" in rep["convergence"] and "assistive" in rep["convergence"]
    table = (tmp_path / "paper" / "table.md").read_text()
    assert table.startswith("**UNFINISHED") and "| agnostic (UNFINISHED) |" in table
    assert len(rep["unfinished"]) == 1 and rep["unfinished"][0].startswith(str(tmp_path / "1"))


def test_a_job_that_ran_fewer_steps_than_configured_is_unfinished(tmp_path):
    _fake_job(tmp_path / "0", "assistive", [0, 1, 2, 3], 0.5, 6)
    (tmp_path / "0" / "summary.json").write_text(json.dumps({"finished": True, "steps": 5}))
    with pytest.raises(UnfinishedJobs, match="ran 5 of 10 steps"):
        paper_report(str(tmp_path))
