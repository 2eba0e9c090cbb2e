"""Expected value difference (torch_aitl.evd): zero for the true reward and rewards with its optimal
policy, positive for a wrong one, against a slow numpy reference, and batched == one at a time."""

import numpy as np
import pytest
import torch

from torch_aitl.envs.objectworld import make_objectworld
from torch_aitl.evd import expected_value_difference


def loop_evd(T, gamma, p0, r_true, r_hat):
    """EVD the slow way: value iteration by loops for both optimal policies, a dense linear solve for values."""
    S, A, _ = T.shape

    def greedy(r):
        V = np.zeros(S)
        for _ in range(200):  # gamma^200 < 1e-19: converged
            Q = np.array([[r[s] + gamma * T[s, a] @ V for a in range(A)] for s in range(S)])
            V = Q.max(1)
        return Q.argmax(1)

    def value(actions):
        P = np.array([T[s, actions[s]] for s in range(S)])
        return np.linalg.solve(np.eye(S) - gamma * P, r_true)

    return float(p0 @ (value(greedy(r_true)) - value(greedy(r_hat))))


@pytest.fixture
def world():
    return make_objectworld(4, num_objects=5, layout_seed=1, gamma=0.8)


def test_zero_for_the_true_reward_and_its_scalings(world):
    r = world.true_reward()
    out = expected_value_difference(world.mdp, r, torch.stack([r, 3.0 * r, r + 2.0]))
    assert out.shape == (3,)
    assert float(out.abs().max()) < 1e-9


def test_positive_for_a_wrong_reward_and_matches_a_loop(world):
    mdp, r = world.mdp, world.true_reward()
    T = torch.zeros(16, 5, 16).scatter_add_(2, mdp.next_states, mdp.next_probs).numpy()
    g = torch.Generator().manual_seed(0)
    wrong = torch.stack([-r, torch.randn(16, generator=g), torch.randn(16, generator=g)])
    out = expected_value_difference(mdp, r, wrong)
    assert float(out[0]) > 0.1
    for k in range(3):
        ref = loop_evd(T, mdp.gamma, mdp.initial.numpy(), r.numpy(), wrong[k].numpy())
        assert abs(float(out[k]) - ref) < 1e-8


def test_batched_over_worlds_equals_one_at_a_time(world):
    other = world.redraw(5)
    true = torch.stack([world.true_reward(), other.true_reward()])  # (2, S): two worlds, one dynamics
    learned = torch.stack([other.true_reward(), -world.true_reward()])
    start = torch.zeros(16)
    start[[0, 7]] = 0.5
    both = expected_value_difference(world.mdp, true, learned, start=start)
    one = [expected_value_difference(world.mdp, true[k], learned[k], start=start) for k in range(2)]
    assert torch.allclose(both, torch.stack(one), atol=1e-12)
    assert bool((both >= -1e-12).all())


def test_bad_shapes_are_refused(world):
    with pytest.raises(ValueError, match="rewards"):
        expected_value_difference(world.mdp, world.true_reward(), torch.zeros(3, 15))
    with pytest.raises(ValueError, match="start"):
        expected_value_difference(world.mdp, world.true_reward(), torch.zeros(16), start=torch.ones(4))


def test_the_teaching_metric_column():
    from torch_aitl.experiment import build_experiment

    cfg = {"env": {"name": "objectworld", "size": 5, "num_objects": 7}, "teacher": {"name": "agnostic"}, "steps": 2,
           "runs": 2}
    exp = build_experiment(cfg)
    r = exp.world.true_reward()
    assert bool((r > 0).any()) and bool((r < 0).any())  # a world where EVD can be positive
    assert exp.probes.evd and "evd" in exp.columns  # env=objectworld sets metrics.evd=true
    hist = exp.run()
    ref = expected_value_difference(exp.world.mdp, exp.world.true_reward(), exp.learner.reward())
    assert torch.allclose(hist.metrics["evd"][-1], ref, atol=1e-12) and len(hist.metrics["evd"]) == 3
    assert bool((hist.metrics["evd"][0] > 0.1).all())  # lambda_1 = 0: every action ties, far from optimal
    car = build_experiment({"steps": 1, "runs": 1})
    assert "evd" not in car.columns  # off by default: the car world's metrics.csv keeps its columns
    car = build_experiment({"steps": 1, "runs": 1, "metrics": {"evd": True}})
    assert float(car.metrics()["evd"][0]) >= -1e-12
