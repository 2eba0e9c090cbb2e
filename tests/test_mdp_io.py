"""Tests for torch_aitl/mdp_io.py: the .npz format and gymnasium-style P tables."""

import pickle

import numpy as np
import pytest
import torch

from torch_aitl import TabularMDP, feature_expectations, soft_value_iteration, value_iteration
from torch_aitl.evaluation import policy_value
from torch_aitl.mdp_io import load_mdp, mdp_from_gymnasium, save_mdp


def _small_mdp(*, sparse: bool, dtype=torch.float64) -> TabularMDP:
    g = torch.Generator().manual_seed(0)
    S, A, d = 4, 2, 3
    T = torch.rand(S, A, S, generator=g, dtype=torch.float64)
    T[3] = 0
    T[3, :, 3] = 1  # state 3: absorbing terminal
    T /= T.sum(-1, keepdim=True)
    phi = torch.randn(S, d, generator=g, dtype=torch.float64)
    initial = torch.tensor([0.5, 0.25, 0.25, 0.0])
    terminal = torch.tensor([False, False, False, True])
    if sparse:
        return TabularMDP(None, phi, 0.9, initial, terminal, next_states=torch.arange(S).expand(S, A, S), next_probs=T, dtype=dtype)
    return TabularMDP(T, phi, 0.9, initial, terminal, dtype=dtype)


def _arrays(mdp: TabularMDP) -> dict:
    return dict(
        transitions=mdp.transitions.numpy(), features=mdp.features.numpy(), initial=mdp.initial.numpy(),
        terminal=mdp.terminal.numpy(), gamma=np.float64(mdp.gamma),
    )


# ------------------------------------------------------------------------------------ .npz


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_round_trip(tmp_path, sparse, dtype):
    mdp = _small_mdp(sparse=sparse, dtype=dtype)
    save_mdp(tmp_path / "m.npz", mdp)
    back = load_mdp(tmp_path / "m.npz")
    assert back.is_sparse == sparse and back.dtype == dtype and back.gamma == mdp.gamma
    for name in ("transitions", "next_states", "next_probs", "features", "initial", "terminal"):
        a, b = getattr(mdp, name), getattr(back, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert torch.equal(a, b), name
    r = mdp.features @ torch.tensor([1.0, -0.5, 0.2], dtype=dtype)
    torch.testing.assert_close(soft_value_iteration(back, r).V, soft_value_iteration(mdp, r).V, rtol=0, atol=0)


def test_load_converts_dtype_and_accepts_plain_numpy_files(tmp_path):
    mdp = _small_mdp(sparse=False)
    arrays = _arrays(mdp)
    arrays["terminal"] = arrays["terminal"].astype(np.int64)  # 0/1 integers are a valid mask
    np.savez(tmp_path / "plain.npz", **arrays)
    back = load_mdp(tmp_path / "plain.npz", dtype=torch.float32)
    assert back.dtype == torch.float32 and back.terminal.tolist() == [False, False, False, True]


def test_float32_file_loads_as_float64(tmp_path):
    g = torch.Generator().manual_seed(1)
    T = torch.rand(6, 2, 6, generator=g, dtype=torch.float32)
    T /= T.sum(-1, keepdim=True)  # rows sum to 1 only to float32 precision
    mdp = TabularMDP(T, torch.randn(6, 2, generator=g, dtype=torch.float32), 0.9, torch.full((6,), 1 / 6))
    save_mdp(tmp_path / "m32", mdp)  # np.savez adds the .npz suffix
    back = load_mdp(tmp_path / "m32.npz", dtype=torch.float64)
    assert back.dtype == torch.float64
    torch.testing.assert_close(back.transitions, T.double(), rtol=0, atol=0)


def test_optional_terminal_defaults_to_none(tmp_path):
    arrays = _arrays(_small_mdp(sparse=False))
    del arrays["terminal"]
    np.savez(tmp_path / "m.npz", **arrays)
    assert not load_mdp(tmp_path / "m.npz").terminal.any()


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda a: a.pop("features"), r"missing arrays \['features'\]"),
        (lambda a: a.pop("initial"), r"missing arrays \['initial'\]"),
        (lambda a: a.pop("gamma"), r"missing arrays \['gamma'\]"),
        (lambda a: a.pop("transitions"), r"found no transitions"),
        (lambda a: a.update(next_states=np.zeros((4, 2, 1), dtype=np.int64)), "found both"),
        (lambda a: (a.pop("transitions"), a.update(next_states=np.zeros((4, 2, 1), dtype=np.int64))), r"\['next_probs'\]"),
        (lambda a: a.update(terminals=a.pop("terminal")), r"unexpected arrays \['terminals'\]"),
        (lambda a: a.update(features=a["features"][:, 0]), r"`features` has shape \(4,\), expected 2 dimensions"),
        (lambda a: a.update(gamma=np.array([0.9])), r"`gamma` has shape \(1,\), expected 0 dimensions"),
        (lambda a: a.update(transitions=a["transitions"][:, :, :3]), r"transitions: expected shape \(S, A, S\)"),
        (lambda a: a.update(initial=a["initial"][:3]), r"initial: expected shape \(4,\)"),
        (lambda a: a.update(terminal=np.ones(5, dtype=bool)), r"terminal: expected a boolean mask of shape \(4,\)"),
        (lambda a: a.update(transitions=a["transitions"] * 0.9), r"transitions\[0, 0\] sums to 0.9, expected 1"),
        (lambda a: a.update(gamma=np.float64(1.5)), r"gamma: expected a discount in \[0, 1\]"),
        (lambda a: a.update(features=a["features"].astype(np.complex128)), r"`features` has dtype complex128"),
        (lambda a: a.update(terminal=np.array(["a", "b", "c", "d"])), r"`terminal` has dtype <U1, expected boolean"),
    ],
)
def test_malformed_files_name_the_array(tmp_path, edit, match):
    arrays = _arrays(_small_mdp(sparse=False))
    edit(arrays)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match=match) as info:
        load_mdp(tmp_path / "bad.npz")
    assert "bad.npz" in str(info.value)


def test_sparse_next_states_must_be_integer(tmp_path):
    mdp = _small_mdp(sparse=True)
    np.savez(
        tmp_path / "bad.npz", next_states=mdp.next_states.numpy().astype(float), next_probs=mdp.next_probs.numpy(),
        features=mdp.features.numpy(), initial=mdp.initial.numpy(), gamma=0.9,
    )
    with pytest.raises(ValueError, match="`next_states` has dtype float64, expected integer"):
        load_mdp(tmp_path / "bad.npz")


def test_object_arrays_and_pickles_are_refused(tmp_path):
    arrays = _arrays(_small_mdp(sparse=False))
    arrays["features"] = np.array([{"evil": 1}] * 4, dtype=object).reshape(4, 1)
    np.savez(tmp_path / "obj.npz", **arrays)
    with pytest.raises(ValueError, match="`features` is an object array, which is refused"):
        load_mdp(tmp_path / "obj.npz")

    (tmp_path / "m.pkl").write_bytes(pickle.dumps(_arrays(_small_mdp(sparse=False))))
    with pytest.raises(ValueError, match="is a pickle, which is refused"):
        load_mdp(tmp_path / "m.pkl")

    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(ValueError, match="single .npy array"):
        load_mdp(tmp_path / "single.npy")


# ---------------------------------------------------------------------- gymnasium-style P

# A 2x2 FrozenLake written by hand (actions 0 left, 1 down, 2 right, 3 up):
#
#     S F        state 0 = S (start), 1 = F (frozen)
#     H G        state 2 = H (hole),  3 = G (goal, reward 1 on arrival)
#
# Holes and the goal loop on themselves with terminated=True, as in gymnasium.
LEFT, DOWN, RIGHT, UP = range(4)
_MOVES = {0: {LEFT: 0, DOWN: 2, RIGHT: 1, UP: 0}, 1: {LEFT: 0, DOWN: 3, RIGHT: 1, UP: 1}}


def _lake_P(slippery: bool = False) -> dict:
    P = {}
    for s in (0, 1):
        P[s] = {}
        for a in range(4):
            # Slippery: the intended move or either perpendicular one, 1/3 each (duplicates kept).
            moves = [(a - 1) % 4, a, (a + 1) % 4] if slippery else [a]
            P[s][a] = [(1.0 / len(moves), _MOVES[s][m], float(_MOVES[s][m] == 3), _MOVES[s][m] in (2, 3)) for m in moves]
    for s in (2, 3):
        P[s] = {a: [(1.0, s, 0.0, True)] for a in range(4)}
    return P


def test_hand_written_frozen_lake():
    gamma = 0.9
    mdp, reward = mdp_from_gymnasium(_lake_P(), gamma=gamma)
    assert mdp.num_states == 4 and mdp.num_actions == 4 and not mdp.is_sparse
    assert mdp.terminal.tolist() == [False, False, True, True]
    torch.testing.assert_close(mdp.features, torch.eye(4))
    torch.testing.assert_close(mdp.initial, torch.tensor([0.5, 0.5, 0.0, 0.0]))  # uniform over non-terminal
    expected_r = torch.zeros(4, 4)
    expected_r[1, DOWN] = 1.0  # stepping from F onto G
    torch.testing.assert_close(reward, expected_r)
    assert mdp.transitions[0, DOWN, 2] == 1 and mdp.transitions[1, DOWN, 3] == 1

    # By hand: from F, `down` earns 1 and ends; from S the best is `right` then `down`: gamma.
    hard = value_iteration(mdp, reward, state_action=True)
    torch.testing.assert_close(hard.V, torch.tensor([gamma, 1.0, 0.0, 0.0]))
    assert hard.policy[0].argmax() == RIGHT and hard.policy[1].argmax() == DOWN

    soft = soft_value_iteration(mdp, reward, state_action=True)
    assert torch.isfinite(soft.V).all() and (soft.V[:2] > hard.V[:2]).all()  # entropy bonus


def test_slippery_duplicates_are_summed_and_sparse_matches_dense():
    dense, r = mdp_from_gymnasium(_lake_P(slippery=True), gamma=0.9)
    sparse, r_sparse = mdp_from_gymnasium(_lake_P(slippery=True), gamma=0.9, sparse=True)
    # From S, `left` slips to up (stay), left (stay) or down (hole): S twice.
    torch.testing.assert_close(dense.transitions[0, LEFT], torch.tensor([2 / 3, 0.0, 1 / 3, 0.0]))
    torch.testing.assert_close(sparse.dense_transitions(), dense.transitions)
    torch.testing.assert_close(r_sparse, r)
    torch.testing.assert_close(r[1, DOWN], torch.tensor(1 / 3))  # down, or slipping right/left
    a = soft_value_iteration(dense, r, state_action=True)
    b = soft_value_iteration(sparse, r, state_action=True)
    torch.testing.assert_close(a.V, b.V)
    torch.testing.assert_close(feature_expectations(dense, a.policy), feature_expectations(sparse, b.policy, method="iterative"))


def test_accepts_lists_env_objects_and_custom_features():
    class FakeEnv:  # what gymnasium.make returns: a wrapper whose .unwrapped has P and P0
        class unwrapped:
            P = _lake_P()
            initial_state_distrib = np.array([1.0, 0.0, 0.0, 0.0])

    mdp, _ = mdp_from_gymnasium(FakeEnv(), gamma=0.5)
    torch.testing.assert_close(mdp.initial, torch.tensor([1.0, 0.0, 0.0, 0.0]))
    as_lists = [[_lake_P()[s][a] for a in range(4)] for s in range(4)]
    phi = [[0.0, 1.0], [1.0, 1.0], [0.0, 0.0], [2.0, 0.0]]
    mdp2, _ = mdp_from_gymnasium(as_lists, features=phi, initial=[1.0, 0, 0, 0], gamma=0.5, dtype=torch.float32)
    assert mdp2.dtype == torch.float32 and mdp2.num_features == 2
    torch.testing.assert_close(mdp2.transitions.double(), mdp.transitions)
    torch.testing.assert_close(mdp2.features_masked[3], torch.zeros(2, dtype=torch.float32))
    # Without dtype the MDP takes floating features' dtype (as TabularMDP does), else the default.
    assert mdp_from_gymnasium(as_lists, features=np.float32(phi)).mdp.dtype == torch.float32
    assert mdp_from_gymnasium(as_lists, features=np.int64(phi)).mdp.dtype == torch.get_default_dtype()


def test_state_reward():
    P = {s: {a: [(1.0, min(s + 1, 2), float(s), s >= 1)] for a in range(2)} for s in range(3)}
    mdp, r = mdp_from_gymnasium(P, gamma=0.9, state_reward=True)
    assert mdp.terminal.tolist() == [False, False, True]
    torch.testing.assert_close(r, torch.tensor([0.0, 1.0, 0.0]))  # terminal state's reward zeroed
    with pytest.raises(ValueError, match="state_reward=True, but the expected reward of state 1 depends on the action"):
        mdp_from_gymnasium(_lake_P(), state_reward=True)


def test_terminated_into_non_absorbing_state_needs_done_state():
    # Taxi-like: 0 -> 1 -> 2, and `drop` (action 1) at 2 earns 5, ends the episode and lands in
    # state 0, which is not absorbing. A terminal mask cannot say "ends here": an extra state can.
    P = {
        0: {0: [(1.0, 1, -1.0, False)], 1: [(1.0, 0, -2.0, False)]},
        1: {0: [(1.0, 2, -1.0, False)], 1: [(1.0, 1, -2.0, False)]},
        2: {0: [(1.0, 2, -1.0, False)], 1: [(1.0, 0, 5.0, True)]},
    }
    with pytest.raises(ValueError, match=r"P\[2\]\[1\]\[0\]: terminated=True into state 0, which is not absorbing.*done_state=True"):
        mdp_from_gymnasium(P)
    gamma = 0.9
    mdp, r = mdp_from_gymnasium(P, gamma=gamma, done_state=True, initial=[1.0, 0.0, 0.0], features=np.eye(3))
    assert mdp.num_states == 4 and mdp.terminal.tolist() == [False, False, False, True]
    assert mdp.transitions[2, 1, 3] == 1 and mdp.transitions[3, :, 3].eq(1).all()
    torch.testing.assert_close(mdp.initial, torch.tensor([1.0, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(mdp.features[3], torch.zeros(3))
    assert r.shape == (4, 2) and (r[3] == 0).all()
    # By hand: the best route from 0 is forward, forward, drop: -1 - gamma + 5 gamma^2.
    hard = value_iteration(mdp, r, state_action=True)
    torch.testing.assert_close(hard.V[0], torch.tensor(-1 - gamma + 5 * gamma**2))
    torch.testing.assert_close(policy_value(mdp, hard.policy, r, state_action=True), hard.V)


@pytest.mark.parametrize(
    "P, match",
    [
        ({0: {0: [(1.0, 0, 0.0, False)], 1: [(1.0, 0, 0.0, False)]}, 1: {0: [(1.0, 0, 0.0, False)]}}, r"P\[1\]: has 1 actions, expected 2"),
        ({0: {0: [(1.0, 0, 0.0, False)], 2: [(1.0, 0, 0.0, False)]}}, r"P\[0\]: action keys must be 0..1, got \[0, 2\]"),
        ({0: {0: [(1.0, 0, 0.0, False)]}, 2: {0: [(1.0, 0, 0.0, False)]}}, r"P: state keys must be 0..1"),
        ({0: {0: [(0.5, 0, 0.0, False), (0.4, 0, 0.0, False)]}}, r"P\[0\]\[0\]: probabilities sum to 0.9, expected 1"),
        ({0: {0: [(1.0, 3, 0.0, False)]}}, r"P\[0\]\[0\]\[0\]: next_state 3 outside \[0, 1\)"),
        ({0: {0: [(1.0, 0, 0.0)]}}, r"P\[0\]\[0\]\[0\]: expected a tuple \(prob, next_state, reward, terminated\)"),
        ({0: {0: []}}, r"P\[0\]\[0\]: expected a non-empty list"),
        ({0: {0: [(-0.5, 0, 0.0, False), (1.5, 0, 0.0, False)]}}, r"P\[0\]\[0\]\[0\]: probability -0.5 must be finite and >= 0"),
        ({0: {0: [(1.0, 0, float("nan"), False)]}}, r"P\[0\]\[0\]\[0\]: reward nan must be finite"),
        ({0: {0: [(1.0, 0.5, 0.0, False)]}}, r"P\[0\]\[0\]\[0\]: expected numbers"),
        ({}, "P: has no states"),
        ({0: {}}, r"P\[0\]: has no actions"),
    ],
)
def test_malformed_P(P, match):
    with pytest.raises(ValueError, match=match):
        mdp_from_gymnasium(P)


def test_bad_features_and_initial():
    with pytest.raises(ValueError, match=r"features: expected shape \(S, d\) with S = 4"):
        mdp_from_gymnasium(_lake_P(), features=np.eye(3))
    with pytest.raises(ValueError, match=r"initial: expected shape \(4,\)"):
        mdp_from_gymnasium(_lake_P(), initial=[1.0, 0.0])
    with pytest.raises(TypeError, match="P: expected a dict or list indexed by state"):
        mdp_from_gymnasium(42)


# ------------------------------------------------------------------------- real FrozenLake


@pytest.mark.parametrize("slippery", [False, True])
def test_real_frozen_lake(slippery):
    gym = pytest.importorskip("gymnasium")
    env = gym.make("FrozenLake-v1", is_slippery=slippery)
    gamma = 0.95
    mdp, reward = mdp_from_gymnasium(env, gamma=gamma)
    desc = env.unwrapped.desc.reshape(-1)
    assert mdp.terminal.tolist() == [c in (b"H", b"G") for c in desc]
    torch.testing.assert_close(mdp.initial, torch.as_tensor(env.unwrapped.initial_state_distrib, dtype=torch.float64))

    soft = soft_value_iteration(mdp, reward, state_action=True)
    assert torch.isfinite(soft.V).all() and torch.allclose(soft.policy.sum(-1), torch.ones(16))
    mu = feature_expectations(mdp, soft.policy)
    assert torch.isfinite(mu).all() and (mu[mdp.terminal] == 0).all()

    hard = value_iteration(mdp, reward, state_action=True)
    if not slippery:  # six moves from S to G, the reward on the sixth
        torch.testing.assert_close(hard.V[0], torch.tensor(gamma**5))
        return
    # Slippery: the MDP's value of the optimal policy is the environment's discounted return.
    greedy = hard.policy.argmax(-1).tolist()
    base = env.unwrapped
    rng = np.random.default_rng(0)
    returns = []
    for episode in range(2000):
        s, _ = base.reset(seed=int(rng.integers(2**31)))
        ret, disc = 0.0, 1.0
        for _ in range(400):  # gamma^400 ~ 1e-9: truncation does not matter
            s, r, terminated, _, _ = base.step(greedy[s])
            ret, disc = ret + disc * r, disc * gamma
            if terminated:
                break
        returns.append(ret)
    returns = np.asarray(returns)
    assert abs(returns.mean() - hard.V[0].item()) < 4 * returns.std() / np.sqrt(len(returns))


# ---------------------------------------------------------------- messages that say what is wrong


def test_a_file_that_is_not_a_zip_archive_is_named_as_such(tmp_path):
    (tmp_path / "notes.npz").write_text("transitions, features, initial\n")
    with pytest.raises(ValueError, match=r"notes\.npz: is not a zip archive \(it starts with b'transiti'"):
        load_mdp(tmp_path / "notes.npz")
    (tmp_path / "m.pkl").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ValueError, match=r"m\.pkl: is a pickle, which is refused"):
        load_mdp(tmp_path / "m.pkl")


def test_a_start_distribution_only_on_terminal_states_is_refused(tmp_path):
    arrays = _arrays(_small_mdp(sparse=False))
    arrays["initial"] = np.array([0.0, 0.0, 0.0, 1.0])  # state 3 is terminal
    np.savez(tmp_path / "m.npz", **arrays)
    with pytest.raises(ValueError, match=r"m\.npz: initial: every start state \(\[3\]\) is terminal"):
        load_mdp(tmp_path / "m.npz")
    with pytest.raises(ValueError, match=r"every start state \(\[2, 3\]\) is terminal"):
        mdp_from_gymnasium(_lake_P(), initial=[0.0, 0.0, 0.5, 0.5])


def test_wrapped_environments_are_unwrapped_or_named():
    class Lake:  # a toy-text environment: the table lives on the innermost env
        P = _lake_P()

        def step(self, action):
            raise NotImplementedError

    class Wrapper:  # what gymnasium.make puts around it (TimeLimit, OrderEnforcing, ...)
        def __init__(self, env):
            self.env = env

        def step(self, action):
            return self.env.step(action)

    lake, _ = mdp_from_gymnasium(Wrapper(Wrapper(Lake())), gamma=0.5)  # no .unwrapped: the chain is walked
    torch.testing.assert_close(lake.transitions, mdp_from_gymnasium(_lake_P(), gamma=0.5).mdp.transitions)

    class CartPole:
        def step(self, action):
            raise NotImplementedError

    class TimeLimit(Wrapper):
        pass

    with pytest.raises(ValueError, match=r"TimeLimit -> CartPole has no tabular `P` table.*FrozenLake"):
        mdp_from_gymnasium(TimeLimit(CartPole()))


def test_real_wrapped_gymnasium_env_without_a_table_is_named():
    gym = pytest.importorskip("gymnasium")
    env = gym.make("CartPole-v1")  # TimeLimit(OrderEnforcing(PassiveEnvChecker(CartPoleEnv)))
    with pytest.raises(ValueError, match=r"TimeLimit.*CartPoleEnv has no tabular `P` table"):
        mdp_from_gymnasium(env)
    assert mdp_from_gymnasium(gym.make("FrozenLake-v1"), gamma=0.9).mdp.num_states == 16
