"""The assistive teacher warns when no candidate lowers objective (6): the step size is too large."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _train(tmp_path, *overrides):
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "env=gym", "env.id=FrozenLake-v1", "runs=2",
                          "steps=15", "logging.figures=false", f"hydra.run.dir={out}", *overrides],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr
    return res.stderr, json.loads((out / "summary.json").read_text())


def test_a_step_size_too_large_warns_once_and_the_summary_counts_it(tmp_path):
    pytest.importorskip("gymnasium")
    err, summary = _train(tmp_path, "learner.eta=0.5")
    assert err.count("no candidate lowers objective (6)") == 1
    assert "learner.eta=0.05" in err  # what to try, named by key
    assert summary["overshoot_steps_mean"] >= 5


def test_the_default_step_size_does_not_overshoot(tmp_path):
    pytest.importorskip("gymnasium")
    err, summary = _train(tmp_path)
    assert "objective (6)" not in err
    assert summary["overshoot_steps_mean"] == 0.0
