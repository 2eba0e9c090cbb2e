"""Bayesian IRL (torch_aitl/birl.py): gradients against autograd in float64, Q* against value iteration,
counts against a loop, and the MAP on one-step demonstrations."""

import numpy as np
import pytest
import torch

from torch_aitl.birl import (
    fit_birl, hard_policy_iteration, log_likelihood_and_gradient, pair_counts, q_feature_expectations, q_values,
)
from torch_aitl.demonstrations import Demonstrations, sample_trajectories
from torch_aitl.envs import make_gridworld
from torch_aitl.mdp import TabularMDP
from torch_aitl.planning import soft_value_iteration, value_iteration


def random_mdp(seed, S=6, A=3, d=3, gamma=0.9):
    """A dense stochastic MDP with cycles (no terminal state)."""
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.ones(S) * 0.5, size=(S, A))
    return TabularMDP(T, rng.normal(size=(S, d)), gamma, np.full(S, 1 / S), dtype=torch.float64)


def random_counts(mdp, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 3, (mdp.num_states, mdp.num_actions), generator=g).to(torch.float64)


def ref_q_pi(mdp, lam, policy):
    """Q^pi of the linear reward, by a dense solve written out here, differentiable in lam."""
    T = mdp.dense_transitions()
    r = mdp.features_masked @ lam  # (S,)
    P = torch.einsum("sa,sat->st", policy, T)
    V = torch.linalg.solve(torch.eye(mdp.num_states, dtype=r.dtype) - mdp.gamma * P, r)
    return r[:, None] + mdp.gamma * T @ V


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_soft_gradient_matches_autograd_through_soft_value_iteration(seed):
    mdp, C, alpha = random_mdp(seed), random_counts(random_mdp(seed), seed), 3.0
    lam = torch.randn(mdp.num_features, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    ll, grad, _ = log_likelihood_and_gradient(mdp, lam, C, alpha=alpha, q="soft")
    x = lam.clone().requires_grad_(True)
    Q = soft_value_iteration(mdp, x @ mdp.features_masked.T).Q
    ref = (C * torch.log_softmax(alpha * Q, -1)).sum()
    ref.backward()
    assert ll.item() == pytest.approx(ref.item(), rel=1e-10)
    torch.testing.assert_close(grad, x.grad, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hard_gradient_matches_autograd_and_finite_differences(seed):
    mdp, C, alpha = random_mdp(seed), random_counts(random_mdp(seed), seed), 5.0
    lam = torch.randn(mdp.num_features, dtype=torch.float64, generator=torch.Generator().manual_seed(seed + 10))
    ll, grad, _ = log_likelihood_and_gradient(mdp, lam, C, alpha=alpha, q="hard")
    policy = value_iteration(mdp, lam @ mdp.features_masked.T).policy
    assert (policy.max(-1).values == 1).all()  # no tie here: Q* is differentiable at lam
    x = lam.clone().requires_grad_(True)
    ref = (C * torch.log_softmax(alpha * ref_q_pi(mdp, x, policy), -1)).sum()
    ref.backward()
    assert ll.item() == pytest.approx(ref.item(), rel=1e-9)
    torch.testing.assert_close(grad, x.grad, rtol=1e-7, atol=1e-9)
    # The optimal policy does not change within a small step: central differences of the real thing.
    h = 1e-6
    fd = torch.stack([(log_likelihood_and_gradient(mdp, lam + h * e, C, alpha=alpha)[0]
                       - log_likelihood_and_gradient(mdp, lam - h * e, C, alpha=alpha)[0]) / (2 * h)
                      for e in torch.eye(mdp.num_features, dtype=torch.float64)])
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=1e-6)


def test_hard_q_is_value_iterations_from_any_warm_start_and_batched():
    mdp = random_mdp(3, S=8, A=4, d=4)
    lam = torch.randn(5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    ref = value_iteration(mdp, lam @ mdp.features_masked.T)
    for warm in (None, torch.zeros(5, 8, dtype=torch.float64), ref.V + 3.0):
        _, Q, mu_sa, V = hard_policy_iteration(mdp, lam, warm)
        torch.testing.assert_close(Q, ref.Q, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(V, ref.V, rtol=1e-9, atol=1e-9)
    one = torch.stack([q_values(mdp, l)[0] for l in lam])
    torch.testing.assert_close(q_values(mdp, lam)[0], one)


def test_q_feature_expectations_by_a_loop():
    mdp = random_mdp(4)
    policy = torch.softmax(torch.randn(6, 3, dtype=torch.float64), -1)
    T, phi = mdp.dense_transitions().numpy(), mdp.features_masked.numpy()
    P = np.einsum("sa,sat->st", policy.numpy(), T)
    mu = np.linalg.solve(np.eye(6) - 0.9 * P, phi)
    ref = np.zeros((6, 3, 3))
    for s in range(6):
        for a in range(3):
            ref[s, a] = phi[s] + 0.9 * sum(T[s, a, t] * mu[t] for t in range(6))
    np.testing.assert_allclose(q_feature_expectations(mdp, policy).numpy(), ref, rtol=1e-10, atol=1e-12)


def test_pair_counts_by_a_loop_demonstrations_of_any_length():
    mdp = random_mdp(5)
    demos = sample_trajectories(mdp, torch.full((6, 3), 1 / 3, dtype=torch.float64), torch.tensor([0, 1, 2, 2]),
                                horizon=4, generator=torch.Generator().manual_seed(0))
    demos = Demonstrations(demos.states, demos.actions, torch.tensor([1, 4, 2, 0]))
    ref = np.zeros((6, 3))
    for n in range(4):
        for t in range(int(demos.lengths[n])):
            ref[int(demos.states[n, t]), int(demos.actions[n, t])] += 1
    np.testing.assert_array_equal(pair_counts(mdp, demos).numpy(), ref)
    np.testing.assert_array_equal(pair_counts(mdp, demos, unique=True).numpy(), ref > 0)


def paper_like_world(seed, n=5, d=4):
    from torch_aitl.scot import scot

    g = make_gridworld(n, slip=0.0, features="onehot", num_features=d, gamma=0.9, seed=seed)
    rng = np.random.default_rng(seed)
    w = rng.laplace(size=d)
    w = torch.as_tensor(w / np.abs(w).sum())
    return g.mdp, w, scot(g.mdp, w, horizon=1, starts="all")


def test_map_is_at_least_as_likely_as_the_true_reward_and_batched_equals_alone():
    from torch_aitl.scot import greedy_disagreement

    mdp, w, res = paper_like_world(0)
    C = pair_counts(mdp, res.demos, unique=True)
    lam = fit_birl(mdp, C)
    assert lam.norm() <= 1 + 1e-12
    ll_fit = log_likelihood_and_gradient(mdp, lam, C)[0]
    ll_true = log_likelihood_and_gradient(mdp, w / w.norm(), C)[0]
    assert ll_fit >= ll_true - 1e-9
    policy = value_iteration(mdp, lam @ mdp.features_masked.T).policy
    assert greedy_disagreement(mdp, policy, res.bec.expert.optimal) == 0  # SCOT's pairs pin the class down
    other = pair_counts(mdp, res.pool[torch.arange(3)], unique=True)
    both = fit_birl(mdp, torch.stack([C, other]))
    torch.testing.assert_close(both, torch.stack([lam, fit_birl(mdp, other)]))


def test_scot_sets_beat_random_sets_of_their_size_on_one_step_demonstrations():
    """BIRL of SCOT's pairs against BIRL of as many random expert pairs, over several grids."""
    from torch_aitl.scot import greedy_disagreement

    scot_dis, random_dis = [], []
    for seed in range(4):
        mdp, w, res = paper_like_world(seed)
        K = res.picks.numel()
        gen = torch.Generator().manual_seed(seed + 1)
        sets = [res.picks] + [torch.randperm(len(res.pool), generator=gen)[:K] for _ in range(4)]
        lam = fit_birl(mdp, torch.stack([pair_counts(mdp, res.pool[i], unique=True) for i in sets]))
        dis = greedy_disagreement(mdp, value_iteration(mdp, lam @ mdp.features_masked.T).policy, res.bec.expert.optimal)
        scot_dis.append(float(dis[0]))
        random_dis.append(float(dis[1:].mean()))
    assert np.mean(scot_dis) < np.mean(random_dis)


def test_bad_input():
    mdp = random_mdp(0)
    C = random_counts(mdp, 0)
    with pytest.raises(ValueError, match="lam"):
        log_likelihood_and_gradient(mdp, torch.zeros(2, dtype=torch.float64), C)
    with pytest.raises(ValueError, match="q: expected"):
        q_values(mdp, torch.zeros(3, dtype=torch.float64), q="medium")
    with pytest.raises(ValueError, match="alpha"):
        log_likelihood_and_gradient(mdp, torch.zeros(3, dtype=torch.float64), C, alpha=0.0)
    with pytest.raises(ValueError, match="counts"):
        fit_birl(mdp, torch.zeros(6, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="counts"):
        fit_birl(mdp, torch.zeros(5, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="restarts"):
        fit_birl(mdp, C, restarts=0)


def test_fit_command_with_irl_birl_on_one_step_demonstrations(tmp_path):
    """aitl-fit irl=birl: BIRL of an .npz's demonstrations; the weights it writes are fit_birl's."""
    import json
    import os
    import subprocess
    import sys

    from torch_aitl.demonstrations import save_demonstrations
    from torch_aitl.envs.random_grid import make_random_grid
    from torch_aitl.mdp_io import save_mdp
    from torch_aitl.scot import scot

    world = make_random_grid(4, 3, gamma=0.9, seed=1)
    save_mdp(tmp_path / "grid.npz", world.mdp)
    demos = scot(world.mdp, world.true_weights, horizon=1, starts="all").pool
    save_demonstrations(tmp_path / "demos.npz", demos)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-m", "torch_aitl.app.fit", f"hydra.run.dir={tmp_path / 'out'}", "env=npz",
                          f"env.path={tmp_path / 'grid.npz'}", f"demos={tmp_path / 'demos.npz'}", "irl=birl",
                          "logging.progress=false", "logging.tensorboard=false", "logging.figures=false"],
                         env={**os.environ, "PYTHONPATH": root}, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    with np.load(tmp_path / "out" / "reward.npz") as f:
        weights = torch.as_tensor(f["weights"])
    torch.testing.assert_close(weights, fit_birl(world.mdp, pair_counts(world.mdp, demos)))
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["options"]["irl"] == "birl"


def test_the_default_search_finds_a_map_on_the_scot_paper_grid_that_128_directions_missed():
    """Seed 12 of ``aitl-scot experiment=scot_paper``: from the 8 most likely of 128 random
    directions the search kept an iterate less likely than the true reward; from the default 512
    it finds one at least as likely (docs/teachers.md)."""
    from torch_aitl.envs.random_grid import make_random_grid
    from torch_aitl.scot import scot

    world = make_random_grid(seed=12)
    mdp, w = world.mdp, world.true_weights
    res = scot(mdp, w, horizon=1, starts="all")
    C = pair_counts(mdp, res.pool[res.picks], unique=True)
    lam = fit_birl(mdp, C)
    ll_fit = log_likelihood_and_gradient(mdp, lam, C)[0]
    ll_true = log_likelihood_and_gradient(mdp, w / w.norm(), C)[0]
    assert ll_fit >= ll_true - 1e-9
