"""Batch MCE-IRL (torch_aitl.fit): the optimality condition, recovery, outputs and bad inputs.

The MDPs are tiny cyclic grids built here (every action can be undone, so there are cycles),
small enough that soft value iteration converges in a few hundred sweeps.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from torch_aitl.demonstrations import Demonstrations, discounted_feature_counts, sample_trajectories
from torch_aitl.envs.tabular import TabularWorld
from torch_aitl.evaluation import feature_expectations, occupancy_from, policy_value
from torch_aitl.app.fit import write_fit_outputs
from torch_aitl.fit import check_demonstrations, demo_occupancy, fit_reward
from torch_aitl.mdp import TabularMDP
from torch_aitl.planning import soft_value_iteration

# Moves of the grid: stay, up, down, left, right (off-grid moves stay put).
MOVES = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))


def grid_mdp(n: int, *, slip: float = 0.2, gamma: float = 0.8, d: int = 3, goal: int | None = None, seed: int = 0):
    """``n x n`` grid, 5 actions moving as intended w.p. ``1 - slip`` (staying otherwise), random features.

    Written the slow obvious way. ``goal``: an absorbing terminal state. Start: uniform over the
    non-terminal cells.
    """
    S = n * n
    T = np.zeros((S, len(MOVES), S))
    for s in range(S):
        r, c = divmod(s, n)
        for a, (dr, dc) in enumerate(MOVES):
            rr, cc = min(max(r + dr, 0), n - 1), min(max(c + dc, 0), n - 1)
            T[s, a, rr * n + cc] += 1 - slip
            T[s, a, s] += slip
    if goal is not None:
        T[goal] = 0
        T[goal, :, goal] = 1
    rng = np.random.default_rng(seed)
    phi = rng.random((S, d))
    terminal = np.zeros(S, dtype=bool)
    if goal is not None:
        terminal[goal] = True
    p0 = (~terminal).astype(float) / (~terminal).sum()
    return TabularMDP(T, phi, gamma, p0, terminal, dtype=torch.float64)


def expert_demos(mdp: TabularMDP, w: torch.Tensor, n: int, *, horizon: int = 160, seed: int = 0, scale: float = 3.0):
    policy = soft_value_iteration(mdp, scale * (mdp.features_masked @ w.double())).policy
    starts = torch.multinomial(mdp.initial, n, replacement=True, generator=torch.Generator().manual_seed(seed))
    demos = sample_trajectories(mdp, policy, starts, horizon=horizon, generator=torch.Generator().manual_seed(seed + 1))
    return policy, demos


def start_dist(mdp, demos):
    return torch.bincount(demos.start_states, minlength=mdp.num_states).double() / len(demos)


W = torch.tensor([1.0, -0.5, 0.3], dtype=torch.float64)


# ------------------------------------------------------------------------ optimality condition


@pytest.mark.parametrize("optimizer", ["lbfgs", "adam", "sgd"])
def test_state_reward_matches_the_demonstrations_feature_counts(optimizer):
    # The MCE optimality condition, checked independently of the fit's own bookkeeping:
    # mu^pi from the demonstrations' start distribution (exact policy evaluation) equals the
    # demonstrations' mean discounted feature counts. 0.8^160 ~ 3e-16: truncation is negligible.
    mdp = grid_mdp(3)
    _, demos = expert_demos(mdp, W, 60)
    tol = 1e-8 if optimizer == "lbfgs" else 1e-4
    res = fit_reward(mdp, demos, optimizer=optimizer, tol=tol, max_iter=3000, lr=0.2)
    assert res.converged
    mu_demo = discounted_feature_counts(mdp, demos).mean(0)
    mu_pi = start_dist(mdp, demos) @ feature_expectations(mdp, res.policy)
    assert (mu_pi - mu_demo).norm() <= 1.01 * tol + 1e-10
    assert (mu_pi - mu_demo).norm() < 1e-3 * res.history[0]["mu_gap"]
    assert torch.allclose(res.mu_demo, mu_demo, atol=1e-12)
    assert torch.allclose(res.reward, mdp.features_masked @ res.weights)


# Adam on a state-action reward is the same loop as on a state reward (covered by default).
@pytest.mark.parametrize("optimizer", ["lbfgs", pytest.param("adam", marks=pytest.mark.slow)])
def test_state_action_reward_matches_the_demonstrations_pair_counts(optimizer):
    # r(s, a) = <w, psi(s, a)> on random (S, A, 4) features: the condition is on
    # sum_{s,a} rho(s, a) psi(s, a), counted here by a slow loop over the trajectories.
    mdp = grid_mdp(3, seed=1)
    _, demos = expert_demos(mdp, W, 60, seed=2)
    psi = torch.rand(mdp.num_states, mdp.num_actions, 4, generator=torch.Generator().manual_seed(3))
    tol = 1e-8 if optimizer == "lbfgs" else 1e-4
    res = fit_reward(mdp, demos, state_action=True, features=psi, optimizer=optimizer, tol=tol, max_iter=3000, lr=0.2)
    assert res.converged
    assert res.reward.shape == (mdp.num_states, mdp.num_actions)
    counts = torch.zeros(4)
    for i in range(len(demos)):
        for t in range(int(demos.lengths[i])):
            counts += mdp.gamma**t * psi[demos.states[i, t], demos.actions[i, t]]
    counts /= len(demos)
    rho = occupancy_from(mdp, res.policy, start_dist(mdp, demos)).unsqueeze(-1) * res.policy  # (S, A)
    assert (torch.einsum("sa,sad->d", rho, psi) - counts).norm() <= 1.01 * tol + 1e-10


@pytest.mark.parametrize("state_action", [False, True])
def test_with_l2_the_gap_is_l2_times_the_weights(state_action):
    # Stationarity of J - (l2/2)|w|^2: mu^D - mu^pi = l2 w. With l2 > 0 even a free (s, a)
    # table (one-hot psi, d = S A) has a finite optimum.
    mdp = grid_mdp(3, seed=4)
    _, demos = expert_demos(mdp, W, 40, seed=5)
    l2 = 0.1
    tol = 1e-7
    res = fit_reward(mdp, demos, state_action=state_action, l2=l2, tol=tol)
    assert res.converged
    p0 = start_dist(mdp, demos)
    if state_action:
        rho = occupancy_from(mdp, res.policy, p0).unsqueeze(-1) * res.policy
        gap = demo_occupancy(mdp, demos, state_action=True).reshape(-1) - rho.reshape(-1)
        assert res.weights.shape == (mdp.num_states * mdp.num_actions,)
    else:
        gap = discounted_feature_counts(mdp, demos).mean(0) - p0 @ feature_expectations(mdp, res.policy)
    assert (gap - l2 * res.weights).norm() <= 1.01 * tol + 1e-10
    assert gap.norm() > 1e-3  # the regulariser is active: the plain condition does not hold


def test_first_gap_is_that_of_the_uniform_policy():
    # Iteration 0 is w = 0, the uniform policy: its mu_gap, from a plain evaluation.
    mdp = grid_mdp(3)
    _, demos = expert_demos(mdp, W, 30)
    res = fit_reward(mdp, demos, max_iter=1)
    uniform = torch.full((mdp.num_states, mdp.num_actions), 1.0 / mdp.num_actions)
    gap = discounted_feature_counts(mdp, demos).mean(0) - start_dist(mdp, demos) @ feature_expectations(mdp, uniform)
    assert res.history[0]["iteration"] == 0
    assert math.isclose(res.history[0]["mu_gap"], float(gap.norm()), rel_tol=1e-9)
    assert len(res.history) == 2 and not res.converged


def test_objective_is_the_causal_log_likelihood_on_deterministic_terminating_demos():
    # Deterministic moves, an absorbing goal, only trajectories that reached it: the sum
    # sum_tau gamma^tau log pi(a_tau|s_tau) telescopes to <r, rho^xi> - V(s_0) exactly.
    mdp = grid_mdp(3, slip=0.0, goal=8, gamma=0.9)
    # All rewards negative: the expert heads for the goal.
    _, demos = expert_demos(mdp, torch.tensor([-1.0, -1.0, -1.0]), 80, horizon=200)
    ended = mdp.terminal[demos.states[torch.arange(len(demos)), demos.lengths]]
    demos = demos[torch.nonzero(ended).squeeze(-1)]
    assert len(demos) > 40
    res = fit_reward(mdp, demos, max_iter=5)
    for row in res.history:
        assert math.isclose(row["objective"], row["log_likelihood"], rel_tol=1e-9, abs_tol=1e-9)
    assert res.history[-1]["log_likelihood"] > res.history[0]["log_likelihood"]


def test_recovers_a_policy_as_good_as_the_expert():
    # Many demonstrations on a 4 x 4 cyclic grid: the fitted policy's value under the true
    # reward (from P0) is within 2% of the (soft) expert's.
    mdp = grid_mdp(4, seed=6)
    w_true = torch.tensor([1.0, -1.0, 0.5])
    expert, demos = expert_demos(mdp, w_true, 3000, horizon=120, seed=7)
    res = fit_reward(mdp, demos)
    assert res.converged
    r_true = mdp.features_masked @ w_true
    v_expert = mdp.initial @ policy_value(mdp, expert, r_true)
    v_fit = mdp.initial @ policy_value(mdp, res.policy, r_true)
    v_uniform = mdp.initial @ policy_value(mdp, torch.full_like(expert, 0.2), r_true)
    assert abs(v_fit - v_expert) <= 0.02 * abs(v_expert - v_uniform)
    cos = torch.nn.functional.cosine_similarity(res.weights, w_true, dim=0)
    assert cos > 0.95


def test_affine_network_reaches_the_linear_optimum():
    # An MLP without hidden layers is <w, phi> + b; with no terminal state a constant b changes
    # no policy, so its optimum is the linear one: same objective, same policy.
    mdp = grid_mdp(3)
    _, demos = expert_demos(mdp, W, 40)
    linear = fit_reward(mdp, demos)
    spec = {"_target_": "torch_aitl.rewards.MLPReward", "hidden": []}
    res = fit_reward(mdp, demos, reward=spec, seed=3)
    assert res.converged and res.weights is None and res.reward.shape == (mdp.num_states,)
    objs = [row["objective"] for row in res.history]
    assert all(b >= a - 1e-12 for a, b in zip(objs, objs[1:]))  # the line search never goes down
    assert math.isclose(res.final["objective"], linear.final["objective"], rel_tol=1e-10)
    assert torch.allclose(res.policy, linear.policy, atol=1e-6)


def test_callback_sees_every_row_and_can_stop():
    mdp = grid_mdp(3)
    _, demos = expert_demos(mdp, W, 20)
    seen = []
    res = fit_reward(mdp, demos, callback=lambda row: seen.append(row) or row["iteration"] == 2)
    assert [r["iteration"] for r in seen] == [0, 1, 2] and res.history == seen and not res.converged


# -------------------------------------------------------------------------------- bad inputs


def test_demonstrations_of_another_mdp_are_named():
    mdp = grid_mdp(3, slip=0.0)
    _, demos = expert_demos(mdp, W, 5)
    states = demos.states.clone()
    states[2, 1] = 8 if int(states[2, 0]) in (0, 1, 3) else 0  # a cell no single move reaches from the start
    bad = Demonstrations(states, demos.actions, demos.lengths)
    with pytest.raises(ValueError, match="trajectory 2 step 0.*probability 0"):
        fit_reward(mdp, bad)
    big = grid_mdp(4)
    _, far = expert_demos(big, W, 5)
    with pytest.raises(ValueError, match="out of range"):
        check_demonstrations(mdp, far)
    with pytest.raises(TypeError, match="Demonstrations"):
        fit_reward(mdp, demos.states)


def test_bad_arguments_are_named():
    mdp = grid_mdp(3)
    _, demos = expert_demos(mdp, W, 5)
    with pytest.raises(ValueError, match="features: expected \\(S, A, d\\)"):
        fit_reward(mdp, demos, state_action=True, features=torch.zeros(9, 4))
    with pytest.raises(ValueError, match="optimizer"):
        fit_reward(mdp, demos, optimizer="newton")
    with pytest.raises(ValueError, match="l2"):
        fit_reward(mdp, demos, l2=-1.0)
    with pytest.raises(ValueError, match="max_iter"):
        fit_reward(mdp, demos, max_iter=0)
    with pytest.raises(ValueError, match="reward: unknown"):
        fit_reward(mdp, demos, reward="quadratic")
    with pytest.raises(ValueError, match="state rewards"):
        fit_reward(mdp, demos, reward="mlp", state_action=True)


# ----------------------------------------------------------------------------------- outputs


def test_write_fit_outputs(tmp_path):
    mdp = grid_mdp(3)
    world = TabularWorld.from_mdp(mdp, grid_shape=(3, 3), feature_names=["a", "b", "c"])
    _, demos = expert_demos(mdp, W, 20)
    res = fit_reward(mdp, demos)
    out = write_fit_outputs(tmp_path, res, world)
    with np.load(out["reward"]) as f:
        assert np.array_equal(f["weights"], res.weights.numpy())
        assert np.array_equal(f["reward"], res.reward.numpy())
    with open(out["metrics"]) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [h["iteration"] for h in res.history]
    assert float(rows[-1]["mu_gap"]) == res.final["mu_gap"]
    summary = json.loads(open(out["summary"]).read())
    assert summary["converged"] is True and set(summary["weights"]) == {"a", "b", "c"}
    assert (tmp_path / "fit.png").stat().st_size > 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    gaps = [(e.step, e.value) for e in acc.Scalars("fit/mu_gap")]
    assert gaps == [(h["iteration"], pytest.approx(h["mu_gap"], rel=1e-6)) for h in res.history]
    sa = fit_reward(mdp, demos, state_action=True, l2=0.1)
    out = write_fit_outputs(tmp_path / "sa", sa, world, tensorboard=False)
    with np.load(out["reward"]) as f:
        assert f["reward"].shape == (9, 5)
    assert "tensorboard" not in out


def test_frozen_lake_from_files_end_to_end(tmp_path):
    # What `aitl-fit env=npz env.path=M.npz demos=D.npz` will do: a world and
    # demonstrations read from files, a fit, its outputs (with the grid figure). FrozenLake
    # (slippery, cyclic) with one-hot state features: the condition holds per state.
    gymnasium = pytest.importorskip("gymnasium")
    from torch_aitl.demonstrations import load_demonstrations, save_demonstrations
    from torch_aitl.mdp_io import save_mdp

    lake = TabularWorld.from_gymnasium(gymnasium.make("FrozenLake-v1"), gamma=0.9)
    save_mdp(tmp_path / "M.npz", lake.mdp)
    with np.load(tmp_path / "M.npz") as f:
        np.savez(tmp_path / "M.npz", **dict(f), grid_shape=np.array(lake.grid_shape))
    expert = lake.expert_policy("soft", scale=20.0)
    demos = sample_trajectories(lake.mdp, expert, lake.start_states.repeat(100), horizon=300,
                                generator=torch.Generator().manual_seed(0))
    save_demonstrations(tmp_path / "D.npz", demos)

    world = TabularWorld.from_npz(tmp_path / "M.npz")
    demos = load_demonstrations(tmp_path / "D.npz", world.mdp)
    # One feature per state on a stochastic MDP: the sampled state occupancy is no policy's,
    # so the unregularised fit diverges (and says so); with l2 > 0 it is stationary.
    with pytest.warns(RuntimeWarning, match="grow without bound"):
        assert not fit_reward(world.mdp, demos, max_iter=200).converged
    l2, tol = 0.01, 1e-7
    res = fit_reward(world.mdp, demos, l2=l2, tol=tol)
    assert res.converged
    gap = discounted_feature_counts(world.mdp, demos).mean(0) - start_dist(world.mdp, demos) @ feature_expectations(
        world.mdp, res.policy)
    assert (gap - l2 * res.weights).norm() <= 1.01 * tol + 1e-10
    out = write_fit_outputs(tmp_path / "out", res, world, tensorboard=False)
    assert set(out) == {"reward", "metrics", "summary", "figure"}
