"""The curriculum paper's car-driving experiment (docs/teachers.md): the quadratic reward learner against a slow
loop and its gradient against autograd, the warm-up schedule's step sizes, and the preset run at a tiny size with
its table read back the slow way."""

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torch_aitl.config import ConfigError, load_config
from torch_aitl.envs.variants import make_nonlinear_car_world
from torch_aitl.experiment import build_experiment
from torch_aitl.learners import learning_rate
from torch_aitl.rewards import FunctionalReward, QuadraticReward, make_reward_model

ROOT = Path(__file__).resolve().parents[1]


def _slow_quadratic(a, b, features):
    out = []
    for phi in features.tolist():
        lin = sum(x * y for x, y in zip(a.tolist(), phi))
        quad = sum(x * y for x, y in zip(b.tolist(), phi))
        out.append(lin + quad * quad)
    return torch.tensor(out, dtype=torch.float64)


def test_quadratic_reward_matches_a_slow_loop_and_its_gradient_autograd():
    world = make_nonlinear_car_world(0)
    mdp = world.mdp
    module = make_reward_model({"_target_": "torch_aitl.rewards.QuadraticReward", "init": 1.0}, mdp.num_features)
    assert isinstance(module, QuadraticReward)
    fn = FunctionalReward(module, mdp)
    assert torch.equal(fn.theta0, torch.ones(2 * mdp.num_features, dtype=torch.float64))
    gen = torch.Generator().manual_seed(0)
    d = mdp.num_features
    theta = torch.randn(3, 2 * d, generator=gen, dtype=torch.float64)
    mask = mdp.nonterminal.to(torch.float64)
    phi = mdp.features_masked
    for r in range(3):
        slow = _slow_quadratic(theta[r, :d], theta[r, d:], phi) * mask
        assert torch.allclose(fn(theta)[r], slow, rtol=1e-12, atol=1e-12)
    # J^T u against autograd of the slow formula, and against the closed form [phi, 2 (b . phi) phi].
    u = torch.randn(3, mdp.num_states, generator=gen, dtype=torch.float64)
    got = fn.vjp(theta, u)
    for r in range(3):
        th = theta[r].clone().requires_grad_(True)
        rew = (phi @ th[:d] + (phi @ th[d:]) ** 2) * mask
        (want,) = torch.autograd.grad((rew * u[r]).sum(), th)
        assert torch.allclose(got[r], want, rtol=1e-10, atol=1e-12)
        closed = torch.cat([phi, 2 * (phi @ theta[r, d:])[:, None] * phi], 1) * mask[:, None]
        assert torch.allclose(got[r], closed.T @ u[r], rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(lambda t: fn(t), (theta[:1].clone().requires_grad_(True),))
    with pytest.raises(ValueError, match="reward.model.init"):
        QuadraticReward(4, init=float("nan"))


def test_warmup_schedule_steps():
    want = [0.5 / math.sqrt(t) for t in range(1, 501)] + [0.17] * 10
    got = [learning_rate("warmup", 0.17, t, warmup_steps=500, warmup_eta=0.5) for t in range(1, 511)]
    assert got == pytest.approx(want, rel=1e-15)
    assert learning_rate("warmup", 0.17, 1, warmup_steps=0) == 0.17  # no warm-up: the constant from t = 1
    # The learner reads the config's keys: its step at each t, linear and quadratic learners alike.
    for reward in ({"name": "linear"}, {"name": "quadratic", "eta": 0.17}):
        cfg = {"env": {"name": "car_nonlinear"}, "reward": reward, "runs": 1, "steps": 4, "teacher": {"name": "agnostic"},
               "learner": {"schedule": "warmup", "warmup_steps": 2, "warmup_eta": 0.5, "eta": 0.17}}
        exp = build_experiment(cfg)
        assert exp.learner.schedule == "warmup"
        seen = []
        for _ in range(4):
            seen.append(exp.learner.eta_t())
            exp.step()
        assert seen == pytest.approx([0.5, 0.5 / math.sqrt(2), 0.17, 0.17], rel=1e-15)
    with pytest.raises(ConfigError, match="learner.schedule"):
        load_config({"learner": {"schedule": "warmup"}, "teacher": {"name": "assistive", "feedback": "rollouts"}})


def test_the_preset_runs_at_a_tiny_size_and_its_table_reads_the_jobs_metrics(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "train.py", "-m", "experiment=curriculum_paper", "runs=2", "steps=3", "env.layout_seed=0",
           "logging.progress=false", "logging.tensorboard=false", "logging.figures=false", f"hydra.sweep.dir={tmp_path}"]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    out = tmp_path / "curriculum_paper"
    report = json.loads((out / "report.json").read_text())
    assert list(report["teachers"]) == ["Cur", "Cur-L", "Agn", "Omn"] and (out / "curriculum_paper.png").exists()
    for job in sorted(p for p in tmp_path.iterdir() if p.name.isdigit()):
        import yaml

        cfg = yaml.safe_load((job / ".hydra" / "config.yaml").read_text())
        assert cfg["reward"]["name"] == "quadratic" and cfg["reward"]["radius"] is None
        assert cfg["reward"]["eta"] == 0.17 and cfg["learner"]["schedule"] == "constant" and cfg["steps"] == 3
        with open(job / "metrics.csv") as f:
            rows = [r for r in csv.DictReader(f) if r["step"] == "3"]
        mean = sum(float(r["value_gap"]) for r in rows) / len(rows)
        t = cfg["teacher"]
        name = {"agnostic": "Agn", "assistive": "Omn"}.get(t["name"]) or ("Cur-L" if t["variant"] == "learner" else "Cur")
        if t["name"] in ("curriculum", "assistive"):
            assert t["demos_per_start"] == 10
        if t["name"] == "curriculum":
            assert t["expert"] == "optimal"
        assert report["teachers"][name]["final_by_layout"]["0"] == pytest.approx(mean, rel=1e-9)
    table = (out / "table.md").read_text()
    assert "| Cur-L |" in table and "3.49" in table
