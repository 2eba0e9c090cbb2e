"""learner.eta=auto: the step size scaled to the MDP (torch_aitl.step_size)."""

import itertools

import pytest
import torch

from torch_aitl.config import load_config
from torch_aitl.experiment import build_experiment, build_world
from torch_aitl.mdp import TabularMDP
from torch_aitl.step_size import B_REF, ETA_REF, default_eta, feature_bound


def _tiny(gamma=0.9, terminal=None):
    g = torch.Generator().manual_seed(0)
    T = torch.rand(3, 2, 3, generator=g, dtype=torch.float64)
    phi = torch.rand(3, 2, generator=g, dtype=torch.float64) * 3
    return TabularMDP(T / T.sum(-1, keepdim=True), phi, gamma, torch.tensor([1.0, 0, 0], dtype=torch.float64), terminal=terminal)


def _brute(mdp, horizon=None):
    """max over every deterministic stationary policy of E[sum_t gamma^t ||phi(s_t)||], by a linear solve
    (or ``horizon`` steps of the policy's own recursion)."""
    r = mdp.features_masked.norm(dim=-1)
    T = mdp.transitions * mdp.nonterminal[:, None, None]
    best = torch.zeros_like(r)
    for acts in itertools.product(range(mdp.num_actions), repeat=mdp.num_states):
        P = T[torch.arange(mdp.num_states), torch.tensor(acts)]
        if horizon is None:
            v = torch.linalg.solve(torch.eye(mdp.num_states, dtype=r.dtype) - mdp.gamma * P, r)
        else:
            v = torch.zeros_like(r)
            for _ in range(horizon):
                v = r + mdp.gamma * P @ v
        best = torch.maximum(best, v)
    return float(best.max())


@pytest.mark.parametrize("terminal,horizon", [(None, None), ([False, False, True], None), (None, 4)])
def test_feature_bound_is_the_best_policys_discounted_feature_norm(terminal, horizon):
    mdp = _tiny(terminal=None if terminal is None else torch.tensor(terminal))
    assert feature_bound(mdp, horizon) == pytest.approx(_brute(mdp, horizon), rel=1e-5)


def test_the_car_world_keeps_the_papers_step_size():
    mdp = build_world(load_config({})).mdp
    assert feature_bound(mdp) == pytest.approx(B_REF, rel=1e-6)
    assert default_eta(mdp) == ETA_REF == 0.5


def test_a_longer_horizon_gets_a_smaller_step():
    """The bound grows with the time to termination; the step shrinks as its square."""
    short, long_ = _tiny(gamma=0.5), _tiny(gamma=0.95)
    assert default_eta(long_) < default_eta(short)
    ratio = (feature_bound(long_) / feature_bound(short)) ** 2
    assert default_eta(short) / default_eta(long_) == pytest.approx(ratio, rel=0.1)  # two figures


@pytest.mark.parametrize("eta,expected", [("auto", 0.014), (0.2, 0.2)])
def test_frozenlake_resolves_auto_and_keeps_explicit_values(eta, expected):
    pytest.importorskip("gymnasium")
    exp = build_experiment({"env": {"name": "gym", "id": "FrozenLake-v1"}, "runs": 1, "steps": 1,
                            "learner": {"eta": eta}})
    assert exp.learner.eta == expected
    assert exp.summary()["learner_eta"] == expected
