"""Trajectory sampling, the padded Demonstrations layout, discounted feature counts and npz I/O."""

import math

import numpy as np
import pytest
import torch

from torch_aitl import (
    Demonstrations,
    TabularMDP,
    discounted_feature_counts,
    load_demonstrations,
    sample_trajectories,
    save_demonstrations,
)
from torch_aitl.demonstrations import sample_feature_counts

TERMINAL = 5


def small_mdp(sparse=False, gamma=0.9):
    """6 states, 3 actions, some zero transitions; state 5 is terminal (absorbing)."""
    g = torch.Generator().manual_seed(0)
    T = torch.rand(6, 3, 6, generator=g) ** 2
    T[T < 0.15] = 0.0
    T[:, :, TERMINAL] += 0.1  # every trajectory ends eventually
    T = T / T.sum(-1, keepdim=True)
    T[TERMINAL] = 0.0
    T[TERMINAL, :, TERMINAL] = 1.0
    phi = torch.randn(6, 4, generator=g)
    term = torch.zeros(6, dtype=torch.bool)
    term[TERMINAL] = True
    p0 = torch.tensor([0.2, 0.2, 0.2, 0.2, 0.2, 0.0])
    if not sparse:
        return TabularMDP(T, phi, gamma, p0, term)
    K = int((T > 0).sum(-1).max())
    idx = torch.zeros(6, 3, K, dtype=torch.long)
    prob = torch.zeros(6, 3, K)
    for s in range(6):
        for a in range(3):
            succ = torch.nonzero(T[s, a] > 0).flatten()  # ascending, like the dense row
            idx[s, a, : len(succ)] = succ
            prob[s, a, : len(succ)] = T[s, a, succ]
            idx[s, a, len(succ):] = succ[0]  # pad with a real state at probability 0
    return TabularMDP(None, phi, gamma, p0, term, next_states=idx, next_probs=prob)


def policy_with_zeros(seed=1):
    pi = torch.rand(6, 3, generator=torch.Generator().manual_seed(seed))
    pi[0, 2] = 0.0
    pi[3, 0] = 0.0
    return pi / pi.sum(-1, keepdim=True)


def reference_sample(mdp, policy, starts, uniforms):
    """Inverse-CDF sampling with Python loops: the first index whose cumulative mass exceeds u * total."""
    T, term = mdp.dense_transitions().tolist(), mdp.terminal.tolist()

    def pick(probs, u):
        total, acc = sum(probs), 0.0
        for i, p in enumerate(probs):
            acc += p
            if acc > u * total:
                return i
        return len(probs) - 1

    out = []
    H = uniforms.shape[1]
    for n, s in enumerate(starts.tolist()):
        pi = policy[n] if policy.dim() == 3 else policy
        states, actions = [s], []
        while len(actions) < H and not term[s]:
            a = pick(pi[s].tolist(), uniforms[n, len(actions), 0].item())
            s = pick(T[s][a], uniforms[n, len(actions), 1].item())
            actions.append(a)
            states.append(s)
        out.append((states, actions))
    return out


def test_shapes_padding_and_lengths():
    mdp = small_mdp()
    pi = policy_with_zeros()
    starts = torch.tensor([0, 1, 2, 3, 4, TERMINAL] * 50)
    H = 6
    demos = sample_trajectories(mdp, pi, starts, horizon=H, generator=torch.Generator().manual_seed(2))
    N = len(starts)
    assert len(demos) == N and demos.horizon == H
    assert demos.states.shape == (N, H + 1) and demos.actions.shape == (N, H) and demos.lengths.shape == (N,)
    assert demos.states.dtype == demos.actions.dtype == demos.lengths.dtype == torch.long
    assert demos.start_states.tolist() == starts.tolist()
    T = mdp.transitions
    saw_short = saw_full = False
    for n in range(N):
        L = int(demos.lengths[n])
        s, a = demos.states[n].tolist(), demos.actions[n].tolist()
        # Stops exactly at the first terminal state, or at the horizon.
        assert all(not mdp.terminal[x] for x in s[:L])
        assert L == H or mdp.terminal[s[L]]
        saw_short |= 0 < L < H
        saw_full |= L == H
        # Padding with -1 after the end, real indices before it.
        assert s[L + 1:] == [-1] * (H - L) and a[L:] == [-1] * (H - L)
        assert all(0 <= x < 6 for x in s[: L + 1]) and all(0 <= x < 3 for x in a[:L])
        # Only moves with positive probability.
        for t in range(L):
            assert pi[s[t], a[t]] > 0 and T[s[t], a[t], s[t + 1]] > 0
        assert demos.mask[n].tolist() == [True] * L + [False] * (H - L)
    assert saw_short and saw_full
    # A trajectory starting in the terminal state is empty.
    assert (demos.lengths[starts == TERMINAL] == 0).all()


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("batched_policy", [False, True])
def test_explicit_uniforms_match_loop_reference(sparse, batched_policy):
    mdp = small_mdp(sparse=sparse)
    g = torch.Generator().manual_seed(3)
    starts = torch.randint(0, 5, (40,), generator=g)
    pi = torch.softmax(torch.randn(40, 6, 3, generator=g), -1) if batched_policy else policy_with_zeros()
    u = torch.rand(40, 7, 2, generator=g)
    demos = sample_trajectories(mdp, pi, starts, horizon=7, uniforms=u)
    again = sample_trajectories(mdp, pi, starts, horizon=7, uniforms=u.clone())
    assert torch.equal(demos.states, again.states) and torch.equal(demos.actions, again.actions)
    for n, (states, actions) in enumerate(reference_sample(mdp, pi, starts, u)):
        L = len(actions)
        assert int(demos.lengths[n]) == L
        assert demos.states[n, : L + 1].tolist() == states
        assert demos.actions[n, :L].tolist() == actions


def test_dense_and_sparse_sample_the_same_with_the_same_uniforms():
    dense, sparse = small_mdp(), small_mdp(sparse=True)
    pi = policy_with_zeros()
    starts = torch.arange(5).repeat(20)
    u = torch.rand(100, 9, 2, generator=torch.Generator().manual_seed(4))
    a = sample_trajectories(dense, pi, starts, horizon=9, uniforms=u)
    b = sample_trajectories(sparse, pi, starts, horizon=9, uniforms=u)
    assert torch.equal(a.states, b.states) and torch.equal(a.actions, b.actions) and torch.equal(a.lengths, b.lengths)


def test_same_seed_same_samples_other_seed_other_samples():
    mdp = small_mdp()
    pi = policy_with_zeros()
    starts = torch.arange(5).repeat(10)

    def draw(seed):
        return sample_trajectories(mdp, pi, starts, horizon=8, generator=torch.Generator().manual_seed(seed))

    a, b, c = draw(5), draw(5), draw(6)
    assert torch.equal(a.states, b.states) and torch.equal(a.actions, b.actions) and torch.equal(a.lengths, b.lengths)
    assert not torch.equal(a.states, c.states)


def test_uniform_streams_make_trajectories_independent_of_batching():
    # A run's trajectories depend only on its own uniforms, not on who it is batched with.
    mdp = small_mdp()
    pi = policy_with_zeros()
    g = torch.Generator().manual_seed(7)
    starts = torch.randint(0, 5, (30,), generator=g)
    u = torch.rand(30, 8, 2, generator=g)
    whole = sample_trajectories(mdp, pi, starts, horizon=8, uniforms=u)
    part = sample_trajectories(mdp, pi, starts[10:20], horizon=8, uniforms=u[10:20])
    assert torch.equal(whole.states[10:20], part.states) and torch.equal(whole.actions[10:20], part.actions)
    sub = whole[10:20]
    assert torch.equal(sub.states, part.states) and torch.equal(sub.lengths, part.lengths)
    one = whole[3]
    assert len(one) == 1 and torch.equal(one.states[0], whole.states[3])


def test_batched_policy_row_n_drives_trajectory_n():
    mdp = small_mdp()
    N = 12
    pi = torch.zeros(N, 6, 3)
    chosen = torch.arange(N) % 3
    pi[torch.arange(N), :, chosen] = 1.0  # trajectory n always takes action n % 3
    demos = sample_trajectories(mdp, pi, torch.zeros(N, dtype=torch.long), horizon=5,
                                generator=torch.Generator().manual_seed(8))
    for n in range(N):
        L = int(demos.lengths[n])
        assert demos.actions[n, :L].tolist() == [int(chosen[n])] * L


def test_action_and_successor_frequencies_match_probabilities():
    mdp = small_mdp()
    pi = policy_with_zeros()
    n = 20000
    demos = sample_trajectories(mdp, pi, torch.full((n,), 1), horizon=1, generator=torch.Generator().manual_seed(9))
    a0 = demos.actions[:, 0]
    for a in range(3):
        p = pi[1, a].item()
        freq = (a0 == a).double().mean().item()
        assert abs(freq - p) <= 5 * math.sqrt(p * (1 - p) / n) + 1e-12
    # Successors of (1, a) for the most common action.
    a = int(pi[1].argmax())
    nxt = demos.states[a0 == a, 1]
    m = len(nxt)
    for t in range(6):
        p = mdp.transitions[1, a, t].item()
        freq = (nxt == t).double().mean().item()
        assert abs(freq - p) <= 5 * math.sqrt(p * (1 - p) / m) + 1e-12


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_extreme_uniforms_never_pick_zero_probability_entries(dtype):
    # State 0 only ever takes action 1 (zero mass before and after it), and from (0, 1) the
    # successors are states 2 and 3 only. u = 0 and u just below 1 (1 - 2^-30 rounds up to 1 in
    # float32) sit on the boundaries of the inverse CDF.
    T = torch.zeros(6, 3, 6)
    T[:, :, TERMINAL] = 1.0
    T[0, 1] = torch.tensor([0.0, 0.0, 0.25, 0.75, 0.0, 0.0])
    phi = torch.zeros(6, 1)
    mdp = TabularMDP(T, phi, 0.9, torch.ones(6) / 6, torch.arange(6) == TERMINAL, dtype=dtype)
    pi = torch.ones(6, 3, dtype=dtype) / 3
    pi[0] = torch.tensor([0.0, 1.0, 0.0])
    for u in (0.0, 1 - 2**-30, 1 - 2**-53):
        demos = sample_trajectories(mdp, pi, torch.tensor([0]), horizon=1, uniforms=torch.full((1, 1, 2), u))
        assert demos.actions[0, 0] == 1
        assert demos.states[0, 1] == (2 if u == 0.0 else 3)


def test_sampling_input_errors():
    mdp = small_mdp()
    pi = policy_with_zeros()
    with pytest.raises(ValueError, match="horizon"):
        sample_trajectories(mdp, pi, torch.tensor([0]), horizon=0)
    with pytest.raises(ValueError, match="policy"):
        sample_trajectories(mdp, pi[:5], torch.tensor([0]), horizon=3)
    with pytest.raises(ValueError, match="policy"):
        sample_trajectories(mdp, pi.expand(2, 6, 3), torch.tensor([0, 1, 2]), horizon=3)
    with pytest.raises(ValueError, match="starts"):
        sample_trajectories(mdp, pi, torch.tensor([0, 6]), horizon=3)
    with pytest.raises(ValueError, match="uniforms"):
        sample_trajectories(mdp, pi, torch.tensor([0, 1]), horizon=3, uniforms=torch.rand(2, 4, 2))


# ------------------------------------------------------------------------- feature counts


def test_discounted_feature_counts_match_loop():
    mdp = small_mdp(gamma=0.8)
    pi = policy_with_zeros()
    starts = torch.tensor([0, 1, 2, 3, 4, TERMINAL] * 5)
    demos = sample_trajectories(mdp, pi, starts, horizon=7, generator=torch.Generator().manual_seed(10))
    mu = discounted_feature_counts(mdp, demos)
    assert mu.shape == (30, 4)
    phi = mdp.features.tolist()
    for n in range(30):
        ref = [0.0] * 4
        for t in range(int(demos.lengths[n])):
            s = int(demos.states[n, t])
            for k in range(4):
                ref[k] += 0.8**t * phi[s][k]
        torch.testing.assert_close(mu[n], torch.tensor(ref), rtol=0, atol=1e-12)
    assert (mu[starts == TERMINAL] == 0).all()


def test_discounted_feature_counts_by_hand():
    # Two hand-written trajectories: 0 -> 1 -> 2 (length 2) and 3 (length 0) in a horizon 3 layout.
    mdp = small_mdp(gamma=0.5)
    demos = Demonstrations(
        states=torch.tensor([[0, 1, 2, -1], [3, -1, -1, -1]]),
        actions=torch.tensor([[0, 2, -1], [-1, -1, -1]]),
        lengths=torch.tensor([2, 0]),
    )
    mu = discounted_feature_counts(mdp, demos)
    torch.testing.assert_close(mu[0], mdp.features[0] + 0.5 * mdp.features[1])
    torch.testing.assert_close(mu[1], torch.zeros(4))


# ------------------------------------------------------------------------ Demonstrations


def test_demonstrations_validate_layout():
    ok = dict(states=torch.zeros(2, 4, dtype=torch.long), actions=torch.zeros(2, 3, dtype=torch.long),
              lengths=torch.tensor([3, 1]))
    Demonstrations(**ok)
    with pytest.raises(ValueError, match=r"\(N, H\+1\)"):
        Demonstrations(**{**ok, "states": torch.zeros(2, 3, dtype=torch.long)})
    with pytest.raises(ValueError, match=r"expected states"):
        Demonstrations(**{**ok, "lengths": torch.zeros(2, 1, dtype=torch.long)})
    with pytest.raises(ValueError, match=r"lengths must lie in \[0, 3\]"):
        Demonstrations(**{**ok, "lengths": torch.tensor([4, 1])})
    with pytest.raises(ValueError, match=r"lengths must lie"):
        Demonstrations(**{**ok, "lengths": torch.tensor([-1, 1])})


def test_check_against_mdp():
    mdp = small_mdp()
    good = Demonstrations(torch.tensor([[0, 1, -1]]), torch.tensor([[2, -1]]), torch.tensor([1]))
    good.check(mdp)
    with pytest.raises(ValueError, match="state index"):
        Demonstrations(torch.tensor([[6, 1, -1]]), torch.tensor([[2, -1]]), torch.tensor([1])).check(mdp)
    with pytest.raises(ValueError, match="action index"):
        Demonstrations(torch.tensor([[0, 1, -1]]), torch.tensor([[3, -1]]), torch.tensor([1])).check(mdp)
    with pytest.raises(ValueError, match="action index"):
        Demonstrations(torch.tensor([[0, 1, -1]]), torch.tensor([[-1, -1]]), torch.tensor([1])).check(mdp)


# ------------------------------------------------------------------------------ save / load


def test_save_load_round_trip(tmp_path):
    mdp = small_mdp()
    demos = sample_trajectories(mdp, policy_with_zeros(), torch.arange(6).repeat(3), horizon=5,
                                generator=torch.Generator().manual_seed(11))
    path = tmp_path / "demos.npz"
    save_demonstrations(path, demos)
    with np.load(path, allow_pickle=False) as f:
        assert sorted(f.files) == ["actions", "lengths", "states"]
    for loaded in (load_demonstrations(path), load_demonstrations(path, mdp)):
        assert torch.equal(loaded.states, demos.states)
        assert torch.equal(loaded.actions, demos.actions)
        assert torch.equal(loaded.lengths, demos.lengths)
        assert loaded.states.dtype == torch.long
    torch.testing.assert_close(discounted_feature_counts(mdp, load_demonstrations(path)),
                               discounted_feature_counts(mdp, demos))


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def test_load_rejects_malformed_files(tmp_path):
    mdp = small_mdp()
    states = np.array([[0, 1, -1]])
    actions = np.array([[2, -1]])
    lengths = np.array([1])
    with pytest.raises(ValueError, match=r"missing arrays \['lengths'\]"):
        load_demonstrations(_write(tmp_path / "a.npz", states=states, actions=actions))
    with pytest.raises(ValueError, match="states must be integer"):
        load_demonstrations(_write(tmp_path / "b.npz", states=states.astype(float), actions=actions, lengths=lengths))
    with pytest.raises(ValueError, match="lengths must be integer"):
        load_demonstrations(_write(tmp_path / "c.npz", states=states, actions=actions, lengths=lengths > 0))
    with pytest.raises(ValueError, match=r"\(N, H\+1\)"):
        load_demonstrations(_write(tmp_path / "d.npz", states=states[:, :2], actions=actions, lengths=lengths))
    with pytest.raises(ValueError, match="lengths must lie"):
        load_demonstrations(_write(tmp_path / "e.npz", states=states, actions=actions, lengths=np.array([5])))
    with pytest.raises(ValueError, match="state index"):
        load_demonstrations(_write(tmp_path / "f.npz", states=states + 9, actions=actions, lengths=lengths), mdp)
    with pytest.raises(ValueError):  # object arrays need pickle, which is refused
        load_demonstrations(_write(tmp_path / "g.npz", states=np.array([None, 1], dtype=object),
                                   actions=actions, lengths=lengths))
    np.save(tmp_path / "h.npy", states)
    with pytest.raises(ValueError, match="expected an .npz archive"):
        load_demonstrations(tmp_path / "h.npy")
    (tmp_path / "i.npz").write_text("not an archive")
    with pytest.raises(ValueError):
        load_demonstrations(tmp_path / "i.npz")


# ------------------------------------------------------------- feature counts summed while sampling


def _slow_counts(mdp, trajectories, H):
    """``sum_t gamma^t phi(s_t)`` over each reference trajectory's (state, action) steps, in Python."""
    phi = mdp.features_masked
    out = torch.zeros(len(trajectories), phi.shape[1], dtype=phi.dtype)
    for n, (states, actions) in enumerate(trajectories):
        for t in range(len(actions)):
            out[n] += mdp.gamma**t * phi[states[t]]
    return out


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("policy_kind", ["shared", "per_trajectory", "rows"])
@pytest.mark.parametrize("ends", [True, False])
def test_streamed_counts_are_the_stored_trajectories_counts(sparse, policy_kind, ends):
    """sample_feature_counts draws what sample_trajectories draws (the loop reference's trajectories)
    and sums, step by step, exactly discounted_feature_counts of them (the same products, in order):
    with terminal states and on an MDP whose trajectories never end (every one runs the horizon)."""
    mdp = small_mdp(sparse=sparse)
    if not ends:  # no terminal state: state 5 becomes an ordinary state with cycles
        T = mdp.dense_transitions().clone()
        T[TERMINAL] = torch.softmax(torch.randn(3, 6, generator=torch.Generator().manual_seed(9)), -1)
        mdp = TabularMDP(T, mdp.features, mdp.gamma, mdp.initial)
    g = torch.Generator().manual_seed(4)
    N, H = 60, 9
    starts = torch.randint(0, 5, (N,), generator=g)
    u = torch.rand(N, H, 2, generator=g)
    which = None
    if policy_kind == "shared":
        pi = policy_with_zeros()
    elif policy_kind == "per_trajectory":
        pi = torch.softmax(torch.randn(N, 6, 3, generator=g), -1)
    else:  # 3 policies, each trajectory following one of them (no (N, S, A) copy)
        pi = torch.softmax(torch.randn(3, 6, 3, generator=g), -1)
        which = torch.randint(0, 3, (N,), generator=g)
    mu, kept = sample_feature_counts(mdp, pi, starts, horizon=H, uniforms=u, which=which, keep=True)
    mu_only, none = sample_feature_counts(mdp, pi, starts, horizon=H, uniforms=u, which=which)
    assert none is None and torch.equal(mu, mu_only)
    full = pi if which is None else pi[which]  # the same policies, one row per trajectory
    demos = sample_trajectories(mdp, full, starts, horizon=H, uniforms=u)
    for k in ("states", "actions", "lengths"):
        assert torch.equal(getattr(kept, k), getattr(demos, k)), k
    assert torch.equal(mu, discounted_feature_counts(mdp, demos))
    ref = reference_sample(mdp, full, starts, u)
    assert [len(a) for _, a in ref] == demos.lengths.tolist()
    assert (demos.lengths < H).any() == ends
    torch.testing.assert_close(mu, _slow_counts(mdp, ref, H), rtol=1e-12, atol=1e-12)


def test_streamed_counts_reject_bad_policy_rows():
    mdp = small_mdp()
    pi = torch.softmax(torch.randn(3, 6, 3), -1)
    with pytest.raises(ValueError, match="which: policy rows must lie in"):
        sample_feature_counts(mdp, pi, torch.zeros(4, dtype=torch.long), horizon=3, which=torch.tensor([0, 1, 2, 3]))
    with pytest.raises(ValueError, match="which: expected one policy row"):
        sample_feature_counts(mdp, pi, torch.zeros(4, dtype=torch.long), horizon=3, which=torch.tensor([0, 1]))
