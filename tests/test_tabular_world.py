"""TabularWorld (torch_aitl.envs.tabular): .npz and gymnasium worlds, tasks, the expert, rendering."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from torch_aitl.envs.tabular import TabularWorld, effective_horizon
from torch_aitl.evaluation import feature_expectations, policy_reward, policy_value
from torch_aitl.mdp_io import save_mdp
from torch_aitl.mdp import TabularMDP

gymnasium = pytest.importorskip("gymnasium")


def ring_mdp(gamma: float = 0.9) -> TabularMDP:
    """4 states on a ring (a cycle), actions stay / step forward; state 3 is never a start."""
    S = 4
    T = np.zeros((S, 2, S))
    for s in range(S):
        T[s, 0, s] = 1.0
        T[s, 1, (s + 1) % S] = 1.0
    phi = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0]])
    return TabularMDP(T, phi, gamma, [0.5, 0.25, 0.25, 0.0], dtype=torch.float64)


def write(path, mdp, **extras):
    save_mdp(path, mdp)
    with np.load(path) as f:
        arrays = dict(f)
    np.savez(path, **arrays, **extras)
    return path


# ------------------------------------------------------------------------------------- npz


def test_npz_world_reads_the_optional_arrays(tmp_path):
    mdp = ring_mdp()
    path = write(tmp_path / "m.npz", mdp, true_weights=np.array([1.0, -2.0]), horizon=np.array(7),
                 tasks=np.array([[0, 1], [2, -1]]), feature_names=np.array(["left", "right"]),
                 grid_shape=np.array([2, 2]))
    w = TabularWorld.from_npz(path)
    assert w.feature_names == ("left", "right") and w.horizon == 7 and w.grid_shape == (2, 2)
    assert w.tasks == ((0, 1), (2,)) and w.num_tasks == 2
    assert w.task_starts([1, 0]).tolist() == [2, 0, 1]
    assert [w.task_of(s) for s in range(4)] == [0, 0, 1, -1]
    assert torch.equal(w.task_of(torch.tensor([2, 3])), torch.tensor([1, -1]))
    assert not w.state_action and w.default_init_tasks == () and w.default_probes() == ((0, 1), {"left": 0, "right": 0})
    assert torch.allclose(w.true_reward(), torch.tensor([1.0, -2.0, -1.0, 0.0], dtype=torch.float64))
    assert w.true_reward_sa().shape == (4, 2)
    # the caller's weights and tasks override the file's
    w2 = TabularWorld.from_npz(path, true_weights=[0.5, 0.5], tasks=[[1]], horizon=3)
    assert w2.true_weights.tolist() == [0.5, 0.5] and w2.tasks == ((1,),) and w2.horizon == 3


def test_npz_defaults(tmp_path):
    w = TabularWorld.from_npz(write(tmp_path / "m.npz", ring_mdp()))
    assert w.tasks == ((0,), (1,), (2,))  # every state with P0 > 0
    assert w.true_weights is None and not w.has_true_reward
    assert w.horizon == effective_horizon(0.9)  # no terminal state: discounting decides
    assert 0.9 ** w.horizon <= 1e-3 < 0.9 ** (w.horizon - 1)
    assert w.feature_names == ("f0", "f1") and w.grid_shape is None
    with pytest.raises(ValueError, match="true_weights"):
        w.true_reward()


@pytest.mark.parametrize(
    "extras, match",
    [
        ({"true_weights": np.array([1.0, 2.0, 3.0])}, r"`true_weights` has shape \(3,\), expected \(2,\)"),
        ({"true_weights": np.array([[1.0, 2.0]])}, "`true_weights` has shape"),
        ({"horizon": np.array([3, 4])}, "`horizon`"),
        ({"tasks": np.array([0, 9])}, r"tasks\[1\]: state 9 outside"),
        ({"tasks": np.array([0, 0])}, "must not overlap"),
        ({"grid_shape": np.array([3, 3])}, "grid_shape"),
        ({"feature_names": np.array(["only one"])}, "feature_names: expected 2 names"),
        ({"true_weights": np.array([1.0, 0.0]), "true_reward": np.zeros(4)}, "both `true_weights` and `true_reward`"),
        ({"gridshape": np.array([2, 2])}, r"unexpected arrays \['gridshape'\]"),
    ],
)
def test_npz_errors_name_the_array(tmp_path, extras, match):
    path = write(tmp_path / "m.npz", ring_mdp(), **extras)
    with pytest.raises(ValueError, match=match) as err:
        TabularWorld.from_npz(path)
    assert str(path) in str(err.value)


def test_npz_missing_mdp_array_is_named(tmp_path):
    np.savez(tmp_path / "m.npz", features=np.eye(2), initial=np.array([1.0, 0.0]), gamma=0.9)
    with pytest.raises(ValueError, match="no transitions") as err:
        TabularWorld.from_npz(tmp_path / "m.npz")
    assert "m.npz" in str(err.value)


def test_npz_state_action_reward(tmp_path):
    r = np.arange(8, dtype=float).reshape(4, 2)
    w = TabularWorld.from_npz(write(tmp_path / "m.npz", ring_mdp(), true_reward=r))
    assert w.state_action and w.true_weights is None
    assert np.array_equal(w.true_reward().numpy(), r)


# ------------------------------------------------------------------------------- gymnasium


def frozen_lake_values(env, gamma: float, iters: int = 2000) -> np.ndarray:
    """Optimal values from the environment's own table P, by plain value iteration (slow loops)."""
    P = env.unwrapped.P
    S, A = len(P), len(P[0])
    V = np.zeros(S)
    for _ in range(iters):
        V = np.array([max(sum(p * (r + (0.0 if done else gamma * V[n])) for p, n, r, done in P[s][a]) for a in range(A))
                      for s in range(S)])
    return V


def test_frozen_lake_expert_plans_for_the_transition_reward():
    env = gymnasium.make("FrozenLake-v1")
    w = TabularWorld.from_gymnasium(env, gamma=0.9)
    assert w.grid_shape == (4, 4) and w.cell_labels[0] == "S" and w.cell_labels[15] == "G"
    assert w.state_action and w.true_weights is None  # the reward is paid on entering G: it depends on a
    assert w.tasks == ((0,),) and w.horizon == 100  # P0 is the start cell; the time limit of the spec
    assert w.feature_names[5] == "cell_1_1" and w.mdp.num_features == 16
    # E[R | s, a] from the table, the slow way
    P = env.unwrapped.P
    expected = torch.tensor([[sum(p * r for p, _, r, _ in P[s][a]) for a in range(4)] for s in range(16)])
    expected[w.mdp.terminal] = 0.0
    assert torch.allclose(w.true_reward(), expected)
    # The optimal expert's value under r(s, a) is the environment's optimal return.
    pi = w.expert_policy("optimal")
    v = policy_value(w.mdp, pi, w.true_reward(), state_action=True)
    assert abs(float(v[0]) - frozen_lake_values(env, 0.9)[0]) < 1e-6
    soft = w.expert_policy("soft", scale=50.0)
    uniform = torch.full_like(soft, 0.25)
    v_soft, v_uniform = (float(policy_value(w.mdp, p, w.true_reward(), state_action=True)[0]) for p in (soft, uniform))
    assert v_uniform < v_soft < float(v[0])


def test_frozen_lake_render_shows_greedy_arrows():
    w = TabularWorld.from_gymnasium("FrozenLake-v1", gamma=0.9)
    pi = torch.zeros(16, 4, dtype=torch.float64)
    pi[:, 2] = 1.0  # always right
    lines = w.render(pi).splitlines()
    assert len(lines) == 4
    assert lines[0].split() == ["S>", "F>", "F>", "F>"]
    assert lines[1].split()[1] == "H"  # holes are terminal: no arrow
    assert w.render().splitlines()[3] == "H F F G"
    with pytest.raises(ValueError, match=r"policy: expected shape \(16, 4\)"):
        w.render(pi[:3])


def test_cliff_walking_gets_an_absorbing_done_state():
    w = TabularWorld.from_gymnasium("CliffWalking-v1", gamma=0.9)
    assert w.mdp.num_states == 49 and bool(w.mdp.terminal[48]) and w.grid_shape == (4, 12)
    assert w.tasks == ((36,),) and w.state_action
    text = w.render(w.expert_policy("optimal"))
    assert text.splitlines()[3].startswith("S^ C")  # up, off the cliff row
    assert len(w.feature_names) == w.mdp.num_features == 48


def test_taxi_has_no_grid_and_renders_a_table():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gymnasium.make("Taxi-v3") if "Taxi-v3" in gymnasium.registry and "Taxi-v4" not in gymnasium.registry \
            else gymnasium.make("Taxi-v4")
    w = TabularWorld.from_gymnasium(env, gamma=0.9)
    assert w.grid_shape is None and w.mdp.num_actions == 6 and w.num_tasks == int((env.unwrapped.initial_state_distrib > 0).sum())
    lines = w.render().splitlines()
    assert lines[0].split() == ["state", "task", "term", "action", "p"] and len(lines) == w.mdp.num_states + 1


def test_gymnasium_state_reward_gives_true_weights():
    # A plain P table whose reward does not depend on the action: a state reward, linear in
    # the one-hot features, so true_weights is that reward.
    P = {s: {a: [(1.0, (s + a) % 3, float(s), False)] for a in range(2)} for s in range(3)}

    class Env:
        unwrapped = type("Base", (), {"P": P})()

    w = TabularWorld.from_gymnasium(Env(), gamma=0.5)
    assert not w.state_action
    assert torch.allclose(w.true_weights, torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64))


# ------------------------------------------------------------------------- teaching target


def test_linear_target_for_a_state_action_expert_is_the_best_linear_fit():
    # FrozenLake's expert plans for r(s, a); the learner's reward is linear in one-hot state
    # features. lambda* (linear_target_for_expert, fed the expert's per-state reward so that
    # its value is the expert's own) satisfies the MCE condition against the expert's exact
    # feature expectations from P0.
    from torch_aitl.targets import linear_target_for_expert

    w = TabularWorld.from_gymnasium("FrozenLake-v1", gamma=0.9, is_slippery=False)
    mdp = w.mdp
    expert = w.expert_policy("soft", scale=20.0)
    r_e = policy_reward(mdp, expert, w.true_reward(), state_action=True)  # (S,)
    target = linear_target_for_expert(mdp, expert, r_e)
    mu_e = mdp.initial @ feature_expectations(mdp, expert)
    mu_star = mdp.initial @ feature_expectations(mdp, target.pi_star)
    assert torch.allclose(mu_star, mu_e, atol=1e-6)
    v = policy_value(mdp, expert, w.true_reward(), state_action=True)
    assert torch.allclose(target.expert_value, v, atol=1e-9)


def test_from_mdp_validates():
    mdp = ring_mdp()
    with pytest.raises(ValueError, match=r"true_weights: expected shape \(2,\)"):
        TabularWorld.from_mdp(mdp, true_weights=[1.0])
    with pytest.raises(ValueError, match=r"true_reward: expected shape \(4,\) or \(4, 2\)"):
        TabularWorld.from_mdp(mdp, true_reward=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="action_names"):
        TabularWorld.from_mdp(mdp, action_names=["a"])
    with pytest.raises(ValueError, match="unknown task index 5"):
        TabularWorld.from_mdp(mdp).task_starts([5])
