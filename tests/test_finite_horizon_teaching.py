"""Teaching on the H-step model: ``learner.horizon=finite`` (learners.FiniteHorizonMCEIRL, the targets'
``horizon=``, experiment.model_horizon) and ``train.py env=seals ...`` from the command line."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_aitl.config import ConfigError
from torch_aitl.demonstrations import Demonstrations
from torch_aitl.experiment import build_experiment
from torch_aitl.learners import FiniteHorizonMCEIRL, SequentialMCEIRL, batch_groups
from torch_aitl.likelihood import causal_log_likelihood
from torch_aitl.mdp import TabularMDP
from torch_aitl.planning import soft_value_iteration
from torch_aitl.targets import make_target

ROOT = Path(__file__).resolve().parents[1]
D = torch.float64


def slip_mdp(gamma=1.0, seed=0):
    """5 states, 3 actions, random dense transitions, state 4 absorbing-terminal, 3 random features."""
    g = torch.Generator().manual_seed(seed)
    T = torch.softmax(2 * torch.randn(5, 3, 5, generator=g, dtype=D), -1)
    T[4] = 0.0
    T[4, :, 4] = 1.0
    phi = torch.randn(5, 3, generator=g, dtype=D)
    p0 = torch.tensor([0.5, 0.5, 0.0, 0.0, 0.0], dtype=D)
    return TabularMDP(T, phi, gamma, p0, terminal=torch.tensor([False] * 4 + [True]))


def loop_mu(mdp, policy, H):
    """``(S, d)``: sum_{t<H} gamma^t E[phi(s_t) | s_0 = s], state distributions pushed one step at a time."""
    S = mdp.num_states
    T, phi = mdp.transitions, mdp.features_masked
    out = torch.zeros(S, mdp.num_features, dtype=D)
    for s in range(S):
        dist = torch.zeros(S, dtype=D)
        dist[s] = 1.0
        for t in range(H):
            out[s] += mdp.gamma ** t * dist @ phi
            nxt = torch.zeros(S, dtype=D)
            for x in range(S):
                if mdp.terminal[x]:
                    nxt[x] += dist[x]
                    continue
                for a in range(mdp.num_actions):
                    nxt += dist[x] * policy[t, x, a] * T[x, a]
            dist = nxt
    return out


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_finite_horizon_learner_stats_and_gradient(gamma):
    mdp, H = slip_mdp(gamma), 6
    lam = torch.randn(3, 3, generator=torch.Generator().manual_seed(1), dtype=D)
    learner = FiniteHorizonMCEIRL(mdp, lam, horizon=H, eta=0.1, eval_reward=mdp.features_masked @ lam[0])
    st = learner.stats
    assert st.policy.shape == (3, H, 5, 3) and st.V is None
    for r in range(3):
        torch.testing.assert_close(st.mu[r], loop_mu(mdp, st.policy[r], H), rtol=0, atol=1e-12)
        # the value under eval_reward is <lambda_0, mu>
        torch.testing.assert_close(st.value[r], st.mu[r] @ lam[0], rtol=0, atol=1e-12)
    # The learner's step is minus the gradient of the H-step causal log-likelihood: for a trajectory
    # that reaches the terminal state on deterministic steps it telescopes to <lam, mu^xi> - V_0(s_0),
    # so d/d lam of V_0(s) by autograd through time-indexed soft VI is mu^{pi, s}.
    x = lam.clone().requires_grad_()
    V0 = soft_value_iteration(mdp, x @ mdp.features_masked.T, horizon=H).V[:, 0]
    (grad,) = torch.autograd.grad(V0[:, 1].sum(), x)
    torch.testing.assert_close(grad, st.mu[:, 1], rtol=0, atol=1e-10)
    # ... and the update is lambda - eta (mu^{pi, s} - mu^xi)
    mu_xi = torch.randn(3, 3, generator=torch.Generator().manual_seed(2), dtype=D)
    starts = torch.tensor([0, 1, 1])
    learner.step(starts, mu_xi)
    torch.testing.assert_close(learner.lam, lam - 0.1 * (st.mu[torch.arange(3), starts] - mu_xi), rtol=0, atol=1e-14)
    assert learner.output_policy(True).shape == learner.output_policy(False).shape == (3, H, 5, 3)


def test_h_step_log_likelihood_is_consistent_with_the_learners_policy():
    mdp, H = slip_mdp(1.0), 4
    lam = torch.randn(1, 3, generator=torch.Generator().manual_seed(3), dtype=D)
    learner = FiniteHorizonMCEIRL(mdp, lam, horizon=H, eta=0.1)
    demos = Demonstrations(torch.tensor([[0, 1, 2, 3, 4]]), torch.tensor([[0, 1, 2, 0]]), torch.tensor([4]))
    ll = causal_log_likelihood(learner.stats.policy[0].log(), demos, 1.0, horizon=H)
    by_hand = sum(float(learner.stats.policy[0, t, s, a].log()) for t, (s, a) in enumerate([(0, 0), (1, 1), (2, 2), (3, 0)]))
    assert float(ll) == pytest.approx(by_hand, abs=1e-12)


def test_the_h_step_target_is_the_soft_experts_policy_in_the_identifiable_subspace():
    mdp, H = slip_mdp(1.0), 5
    w = torch.tensor([1.0, -0.5, 0.3], dtype=D)
    tgt = make_target(mdp, w, scale=2.0, horizon=H)
    assert tgt.expert_policy.shape == tgt.pi_star.shape == (H, 5, 3)
    torch.testing.assert_close(tgt.pi_star, tgt.expert_policy, rtol=0, atol=1e-10)
    torch.testing.assert_close(tgt.mu_star, loop_mu(mdp, tgt.expert_policy, H), rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="^expert.kind: 'optimal' is infinite-horizon only"):
        make_target(mdp, w, expert="optimal", horizon=H)


def test_finite_and_infinite_learners_never_share_a_batched_refresh():
    mdp = slip_mdp(0.9)
    lam = torch.zeros(2, 3, dtype=D)
    inf, fin = SequentialMCEIRL(mdp, lam, eta=0.1), FiniteHorizonMCEIRL(mdp, lam, horizon=3, eta=0.1)
    fin2 = FiniteHorizonMCEIRL(mdp, lam, horizon=3, eta=0.1)
    assert batch_groups([inf, fin, fin2, SequentialMCEIRL(mdp, lam, eta=0.2)]) == [[0, 3], [1], [2]]


# ------------------------------------------------------------------------- from a config


def grid_world_file(path: Path) -> Path:
    sys.path.insert(0, str(ROOT / "tests"))
    from test_cli_worlds import write_world

    return write_world(path)


def test_learner_horizon_finite_on_an_npz_world(tmp_path):
    m = grid_world_file(tmp_path / "M.npz")
    base = {"env": {"name": "npz", "path": str(m), "horizon": 7}, "runs": 2, "steps": 3, "init_tasks": []}
    exp = build_experiment({**base, "learner": {"horizon": "finite"}})
    assert isinstance(exp.learner, FiniteHorizonMCEIRL) and exp.learner.horizon == 7
    assert exp.learner.stats.policy.shape == (2, 7, 9, 5) and exp.target.expert_policy.shape == (7, 9, 5)
    hist = exp.run()
    assert hist.stacked()["value_gap"].shape == (4, 2) and np.isfinite(exp.summary()["output_value_gap_mean"])
    assert isinstance(build_experiment(base).learner, SequentialMCEIRL)  # auto on an npz world: infinite
    for over, key in (({"teacher": {"name": "assistive", "feedback": "rollouts"}}, "teacher.feedback"),
                      ({"teacher": {"name": "curriculum"}}, "teacher.name"),
                      ({"expert": {"kind": "optimal"}}, "expert.kind")):
        with pytest.raises(ConfigError, match=f"^{key}=.*with the 7-step model"):
            build_experiment({**base, "learner": {"horizon": "finite"}, **over})


def test_train_py_teaches_on_a_seals_environment(tmp_path):
    pytest.importorskip("seals")
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "env=seals", "env.id=seals/Random-v0", "runs=2",
                          "steps=4", "logging.figures=false", "logging.tensorboard=false", "logging.progress=false",
                          f"hydra.run.dir={out}"], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 5 and all(np.isfinite(float(r["value_gap"])) for r in rows)
    # the learner's first distance is that of lambda_1 = 0 to the 20-step model's target
    world_lam = float(rows[0]["lambda_dist"])
    from torch_aitl.envs.seals_env import seals_world

    world = seals_world("seals/Random-v0")
    tgt = make_target(world.mdp, world.true_weights, scale=10.0, radius=1000.0, horizon=world.finite_horizon)
    assert world_lam == pytest.approx(float(tgt.lam_star.norm()), rel=1e-9)
