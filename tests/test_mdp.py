"""TabularMDP: constructor validation (every error names its field), both transition forms,
and the two primitives ``expect_next`` / ``push_forward`` against plain loops."""

import numpy as np
import pytest
import torch

from torch_aitl import TabularMDP


def random_arrays(S=5, A=3, d=4, seed=0):
    """Random dense transitions ``(S, A, S)`` with some zero entries, features and a start distribution."""
    g = torch.Generator().manual_seed(seed)
    T = torch.rand(S, A, S, generator=g) ** 3
    T[T < 0.05] = 0.0
    T[..., 0] += 1e-3  # keep every row non-empty
    T = T / T.sum(-1, keepdim=True)
    phi = torch.randn(S, d, generator=g)
    p0 = torch.rand(S, generator=g)
    return T, phi, p0 / p0.sum()


def sparse_from_dense(T, pad_index=0):
    """``next_states`` / ``next_probs`` ``(S, A, K)`` listing each row's nonzero successors, zero-padded."""
    S, A, _ = T.shape
    K = int((T > 0).sum(-1).max())
    idx = torch.full((S, A, K), pad_index, dtype=torch.long)
    prob = torch.zeros(S, A, K, dtype=T.dtype)
    for s in range(S):
        for a in range(A):
            succ = torch.nonzero(T[s, a] > 0).flatten()
            idx[s, a, : len(succ)] = succ
            prob[s, a, : len(succ)] = T[s, a, succ]
    return idx, prob


# ---------------------------------------------------------------------------- valid inputs


def test_valid_mdp_stores_fields():
    T, phi, p0 = random_arrays()
    terminal = torch.tensor([False, False, False, False, True])
    mdp = TabularMDP(T, phi, 0.9, p0, terminal)
    assert (mdp.num_states, mdp.num_actions, mdp.num_features) == (5, 3, 4)
    assert mdp.gamma == 0.9 and mdp.dtype == torch.float64 and not mdp.is_sparse
    torch.testing.assert_close(mdp.transitions, T, rtol=0, atol=0)
    # Terminal features are masked; the others untouched.
    torch.testing.assert_close(mdp.features_masked[:4], phi[:4], rtol=0, atol=0)
    assert (mdp.features_masked[4] == 0).all()
    assert mdp.nonterminal.tolist() == [1.0, 1.0, 1.0, 1.0, 0.0]
    assert "S=5" in repr(mdp)


def test_numpy_inputs_accepted():
    T, phi, p0 = random_arrays()
    mdp = TabularMDP(T.numpy(), phi.numpy(), 0.95, p0.numpy(), np.array([0, 0, 1, 0, 0]))
    assert isinstance(mdp.transitions, torch.Tensor) and mdp.dtype == torch.float64
    assert mdp.terminal.dtype == torch.bool and mdp.terminal.tolist() == [False, False, True, False, False]
    torch.testing.assert_close(mdp.features, phi, rtol=0, atol=0)


def test_nested_lists_accepted():
    mdp = TabularMDP([[[0.0, 1.0]], [[0.0, 1.0]]], [[1.0], [2.0]], 0.5, [1.0, 0.0])
    assert (mdp.num_states, mdp.num_actions) == (2, 1)


def test_float32_accepted_with_float32_tolerance():
    T, phi, p0 = random_arrays()
    # float32 rows are off from 1 by rounding; the float32 tolerance must accept them.
    T32 = (T + 1e-6 * torch.rand(T.shape)).float()
    mdp = TabularMDP(T32, phi.float(), 0.9, p0.float())
    assert mdp.dtype == torch.float32 and mdp.transitions.dtype == torch.float32
    assert mdp.initial.dtype == torch.float32
    # An explicit dtype converts everything.
    mdp64 = TabularMDP(T32, phi.float(), 0.9, p0.float(), dtype=torch.float64, atol=1e-4)
    assert mdp64.transitions.dtype == torch.float64


def test_integer_features_get_default_dtype():
    T, _, p0 = random_arrays(d=2)
    mdp = TabularMDP(T, torch.ones(5, 2, dtype=torch.long), 0.9, p0)
    assert mdp.dtype == torch.get_default_dtype()


# ------------------------------------------------------------------------ validation errors


def _kwargs(**over):
    T, phi, p0 = random_arrays()
    kw = dict(transitions=T, features=phi, gamma=0.9, initial=p0)
    kw.update(over)
    return kw


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(features=None), r"^features"),
        (dict(features=torch.ones(5)), r"^features: expected shape \(S, d\)"),
        (dict(features=torch.ones(5, 4, 1)), r"^features: expected shape \(S, d\)"),
        (dict(features=torch.ones(5, 0)), r"^features"),
        (dict(transitions=torch.ones(5, 3) / 3), r"^transitions: expected shape \(S, A, S\)"),
        (dict(transitions=torch.ones(5, 3, 4) / 4), r"^transitions: expected shape \(S, A, S\)"),
        (dict(transitions=torch.ones(4, 3, 5) / 5), r"^transitions: expected shape \(S, A, S\)"),
        (dict(initial=torch.ones(4) / 4), r"^initial: expected shape \(5,\)"),
        (dict(initial=torch.ones(5, 1) / 5), r"^initial: expected shape \(5,\)"),
        (dict(initial=None), r"^initial"),
        (dict(terminal=torch.zeros(4, dtype=torch.bool)), r"^terminal: expected a boolean mask of shape \(5,\)"),
        (dict(terminal=torch.tensor([0, 2, 0, 0, 0])), r"^terminal: expected a boolean mask"),
        (dict(transitions=None), r"^transitions: give exactly one"),
    ],
)
def test_shape_errors_name_the_field(over, match):
    with pytest.raises(ValueError, match=match):
        TabularMDP(**_kwargs(**over))


def test_negative_probability_named():
    T, phi, p0 = random_arrays()
    T[2, 1, 3] = -0.25
    T[2, 1, 0] += 0.25
    with pytest.raises(ValueError, match=r"transitions\[2, 1, 3\] is -0\.25: probabilities must be >= 0"):
        TabularMDP(T, phi, 0.9, p0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nonfinite_probability_named(bad):
    T, phi, p0 = random_arrays()
    T[1, 2, 4] = bad
    with pytest.raises(ValueError, match=r"transitions\[1, 2, 4\] is (nan|inf): probabilities must be finite"):
        TabularMDP(T, phi, 0.9, p0)


def test_row_sum_error_names_state_action_and_sum():
    T, phi, p0 = random_arrays()
    T[3, 1] = T[3, 1] * 0.9
    with pytest.raises(ValueError, match=r"transitions\[3, 1\] sums to 0\.9, expected 1"):
        TabularMDP(T, phi, 0.9, p0)


def test_row_sum_error_reports_first_bad_row():
    T, phi, p0 = random_arrays()
    T[4, 0] = T[4, 0] * 1.5
    T[1, 2] = 0.0
    with pytest.raises(ValueError, match=r"transitions\[1, 2\] sums to 0, expected 1"):
        TabularMDP(T, phi, 0.9, p0)


def test_row_sum_tolerance_is_tight_in_float64():
    T, phi, p0 = random_arrays()
    T[0, 0, 0] += 1e-6
    # Enough digits to see why 1.000001 is not 1.
    with pytest.raises(ValueError, match=r"transitions\[0, 0\] sums to 1\.000001, expected 1"):
        TabularMDP(T, phi, 0.9, p0)
    T[0, 0, 0] -= 1e-6 - 1e-12
    TabularMDP(T, phi, 0.9, p0)  # within 1e-8: accepted


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_nonfinite_features_named(bad):
    T, phi, p0 = random_arrays()
    phi[3, 2] = bad
    with pytest.raises(ValueError, match=r"features\[3, 2\] is (nan|inf|-inf): features must be finite"):
        TabularMDP(T, phi, 0.9, p0)


@pytest.mark.parametrize("gamma", [-0.1, 1.0000001, 1.5, float("nan"), "abc", None])
def test_gamma_outside_unit_interval(gamma):
    with pytest.raises(ValueError, match=r"^gamma: expected"):
        TabularMDP(**_kwargs(gamma=gamma))


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.999999])
def test_gamma_inside_unit_interval(gamma):
    assert TabularMDP(**_kwargs(gamma=gamma)).gamma == gamma


def test_initial_negative():
    p0 = torch.tensor([0.5, 0.7, -0.2, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"^initial: .*>= 0"):
        TabularMDP(**_kwargs(initial=p0))


def test_initial_nan():
    p0 = torch.tensor([0.5, float("nan"), 0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"^initial: .*finite"):
        TabularMDP(**_kwargs(initial=p0))


def test_initial_not_summing_to_one():
    p0 = torch.tensor([0.5, 0.2, 0.2, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"^initial: sums to 0\.9, expected 1"):
        TabularMDP(**_kwargs(initial=p0))


def test_non_float_dtype_rejected():
    with pytest.raises(TypeError, match=r"^dtype"):
        TabularMDP(**_kwargs(dtype=torch.long))


def test_unconvertible_input_is_type_error_naming_field():
    with pytest.raises(TypeError, match=r"^features"):
        TabularMDP(**_kwargs(features=object()))


# ---------------------------------------------------------------------- sparse successor form


def test_sparse_form_matches_dense():
    T, phi, p0 = random_arrays()
    idx, prob = sparse_from_dense(T, pad_index=3)
    mdp = TabularMDP(None, phi, 0.9, p0, next_states=idx, next_probs=prob)
    assert mdp.is_sparse and mdp.transitions is None
    assert "sparse" in repr(mdp)
    torch.testing.assert_close(mdp.dense_transitions(), T, rtol=0, atol=1e-15)


def test_sparse_duplicate_successors_add_up():
    # Two slots naming the same successor: their probabilities add.
    idx = torch.tensor([[[1, 1]], [[1, 0]]])
    prob = torch.tensor([[[0.25, 0.75]], [[1.0, 0.0]]])
    mdp = TabularMDP(None, torch.ones(2, 1), 0.9, [1.0, 0.0], next_states=idx, next_probs=prob)
    torch.testing.assert_close(mdp.dense_transitions(), torch.tensor([[[0.0, 1.0]], [[0.0, 1.0]]]))
    torch.testing.assert_close(mdp.expect_next(torch.tensor([10.0, 3.0])), torch.tensor([[3.0], [3.0]]))


def _sparse_kwargs(**over):
    T, phi, p0 = random_arrays()
    idx, prob = sparse_from_dense(T)
    kw = dict(transitions=None, features=phi, gamma=0.9, initial=p0, next_states=idx, next_probs=prob)
    kw.update(over)
    return kw


def test_sparse_errors_name_the_field():
    kw = _sparse_kwargs()
    with pytest.raises(ValueError, match=r"^next_probs: required"):
        TabularMDP(**_sparse_kwargs(next_probs=None))
    with pytest.raises(ValueError, match=r"^next_states: expected shape \(S, A, K\)"):
        TabularMDP(**_sparse_kwargs(next_states=kw["next_states"][:4]))
    with pytest.raises(ValueError, match=r"^next_probs: expected the shape of next_states"):
        TabularMDP(**_sparse_kwargs(next_probs=kw["next_probs"][..., :-1]))
    bad = kw["next_states"].clone()
    bad[0, 0, 0] = 5
    with pytest.raises(ValueError, match=r"^next_states: indices must lie in \[0, 5\)"):
        TabularMDP(**_sparse_kwargs(next_states=bad))
    with pytest.raises(TypeError, match=r"^next_states: expected an integer tensor"):
        TabularMDP(**_sparse_kwargs(next_states=kw["next_states"].double()))
    probs = kw["next_probs"].clone()
    probs[2, 1] *= 0.5
    with pytest.raises(ValueError, match=r"^next_probs\[2, 1\] sums to 0\.5, expected 1"):
        TabularMDP(**_sparse_kwargs(next_probs=probs))
    probs = kw["next_probs"].clone()
    probs[1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"^next_probs\[1, 0, 0\] is nan"):
        TabularMDP(**_sparse_kwargs(next_probs=probs))
    T, _, _ = random_arrays()
    with pytest.raises(ValueError, match=r"^transitions: give exactly one"):
        TabularMDP(**_sparse_kwargs(transitions=T))


# ------------------------------------------------------------------------------- primitives


@pytest.mark.parametrize("sparse", [False, True])
def test_expect_next_matches_loop(sparse):
    T, phi, p0 = random_arrays(S=6, A=2)
    idx, prob = sparse_from_dense(T)
    mdp = TabularMDP(None, phi, 0.9, p0, next_states=idx, next_probs=prob) if sparse else TabularMDP(T, phi, 0.9, p0)
    V = torch.randn(3, 6, generator=torch.Generator().manual_seed(1))  # a batch of 3 value vectors
    out = mdp.expect_next(V)
    assert out.shape == (3, 6, 2)
    for b in range(3):
        for s in range(6):
            for a in range(2):
                ref = sum(T[s, a, t].item() * V[b, t].item() for t in range(6))
                assert abs(out[b, s, a].item() - ref) < 1e-12
    torch.testing.assert_close(mdp.expect_next(V[0]), out[0])


@pytest.mark.parametrize("sparse", [False, True])
def test_push_forward_matches_loop(sparse):
    T, phi, p0 = random_arrays(S=6, A=2)
    idx, prob = sparse_from_dense(T)
    mdp = TabularMDP(None, phi, 0.9, p0, next_states=idx, next_probs=prob) if sparse else TabularMDP(T, phi, 0.9, p0)
    mass = torch.rand(3, 6, 2, generator=torch.Generator().manual_seed(2))
    out = mdp.push_forward(mass)
    assert out.shape == (3, 6)
    for b in range(3):
        for t in range(6):
            ref = sum(mass[b, s, a].item() * T[s, a, t].item() for s in range(6) for a in range(2))
            assert abs(out[b, t].item() - ref) < 1e-12
    torch.testing.assert_close(mdp.push_forward(mass[1]), out[1])
    # Mass is conserved (rows of T sum to 1).
    torch.testing.assert_close(out.sum(-1), mass.sum((-2, -1)))


@pytest.mark.parametrize("sparse", [False, True])
def test_policy_matrix_matches_loop_and_zeroes_terminal_rows(sparse):
    T, phi, p0 = random_arrays(S=5, A=3)
    idx, prob = sparse_from_dense(T)
    terminal = torch.tensor([False, True, False, False, False])
    mdp = (TabularMDP(None, phi, 0.9, p0, terminal, next_states=idx, next_probs=prob) if sparse
           else TabularMDP(T, phi, 0.9, p0, terminal))
    pi = torch.softmax(torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(3)), -1)
    P = mdp.policy_matrix(pi)
    assert P.shape == (2, 5, 5)
    for b in range(2):
        for s in range(5):
            for t in range(5):
                ref = 0.0 if s == 1 else sum(pi[b, s, a].item() * T[s, a, t].item() for a in range(3))
                assert abs(P[b, s, t].item() - ref) < 1e-12


def test_is_deterministic():
    T, phi, p0 = random_arrays()
    assert not TabularMDP(T, phi, 0.9, p0).is_deterministic()
    det = torch.zeros(5, 3, 5)
    for s in range(5):
        for a in range(3):
            det[s, a, (s + a) % 5] = 1.0
    assert TabularMDP(det, phi, 0.9, p0).is_deterministic()
    idx, prob = sparse_from_dense(det)
    assert TabularMDP(None, phi, 0.9, p0, next_states=idx, next_probs=prob).is_deterministic()


def test_with_initial_and_to():
    T, phi, p0 = random_arrays()
    mdp = TabularMDP(T, phi, 0.9, p0, torch.tensor([0, 0, 0, 0, 1]))
    onehot = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0])
    other = mdp.with_initial(onehot)
    torch.testing.assert_close(other.initial, onehot)
    torch.testing.assert_close(mdp.initial, p0)  # the original is untouched
    with pytest.raises(ValueError, match=r"^initial"):
        mdp.with_initial(torch.tensor([0.5, 0.0, 0.0, 0.0, 0.0]))
    f32 = mdp.to(dtype=torch.float32)
    assert f32.dtype == torch.float32 and f32.transitions.dtype == torch.float32
    assert f32.terminal.tolist() == mdp.terminal.tolist()
    # Up-casting back must not trip the float64 row-sum tolerance on float32 rounding.
    back = f32.to(dtype=torch.float64)
    torch.testing.assert_close(back.transitions, T, rtol=0, atol=1e-6)
    idx, prob = sparse_from_dense(T)
    sp = TabularMDP(None, phi, 0.9, p0, next_states=idx, next_probs=prob).to(dtype=torch.float32)
    assert sp.is_sparse and sp.next_probs.dtype == torch.float32
