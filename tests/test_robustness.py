"""Numerical robustness of planning and evaluation: large rewards, discounts near 1, float32.

The MDP below has the awkward parts real MDPs have: a state nothing reaches, an absorbing state
that is *not* terminal (its value is r / (1 - gamma), the largest in the MDP), and a terminal state.
"""

import functools

import pytest
import torch

from torch_aitl import TabularMDP, feature_expectations, soft_value_iteration, value_iteration
from torch_aitl.evaluation import default_tol, occupancy_from

UNREACHABLE, ABSORBING, TERMINAL = 4, 5, 6


def awkward_mdp(gamma: float, dtype: torch.dtype, *, sparse: bool = False) -> TabularMDP:
    g = torch.Generator().manual_seed(0)
    S, A, d = 7, 3, 3
    T = torch.rand(S, A, S, generator=g, dtype=torch.float64) ** 3
    T[:, :, UNREACHABLE] = 0
    for s in (ABSORBING, TERMINAL):
        T[s] = 0
        T[s, :, s] = 1
    T /= T.sum(-1, keepdim=True)
    phi = torch.randn(S, d, generator=g, dtype=torch.float64)
    initial = torch.tensor([0.5, 0.5, 0, 0, 0, 0, 0], dtype=torch.float64)
    terminal = torch.arange(S) == TERMINAL
    if sparse:
        return TabularMDP(None, phi, gamma, initial, terminal, next_states=torch.arange(S).expand(S, A, S), next_probs=T, dtype=dtype)
    return TabularMDP(T, phi, gamma, initial, terminal, dtype=dtype)


def weights(scale: float, dtype: torch.dtype) -> torch.Tensor:
    # Rewards w @ phi(s) reach |r| ~ 2 * scale.
    return (scale * torch.tensor([1.0, -0.7, 0.4], dtype=torch.float64)).to(dtype)


def run(gamma: float, scale: float, dtype: torch.dtype, grad: str = "implicit", sparse: bool = False) -> dict[str, torch.Tensor]:
    """Soft VI, feature expectations and gradients for one case (computed once, shared by the tests)."""
    return _run(gamma, scale, dtype, grad, sparse)


@functools.cache  # near gamma = 1 soft VI takes ~20k sweeps: share each case between tests
def _run(gamma: float, scale: float, dtype: torch.dtype, grad: str, sparse: bool) -> dict[str, torch.Tensor]:
    mdp = awkward_mdp(gamma, dtype, sparse=sparse)
    w = weights(scale, dtype).requires_grad_()
    res = soft_value_iteration(mdp, w @ mdp.features.T, grad=grad)
    mu = feature_expectations(mdp, res.policy)
    # grad of E_P0[V_soft] is the learner's mu^pi (the MCE-IRL gradient), a first-order quantity.
    (grad_v,) = torch.autograd.grad((mdp.initial * res.V).sum(), w, retain_graph=not sparse)
    out = dict(V=res.V, Q=res.Q, policy=res.policy, log_policy=res.log_policy, mu=mu, grad_v=grad_v)
    if not sparse:  # on the sparse MDP it is autograd through ~30k Neumann steps of the iterative solver
        # grad of sum(mu^pi): second order (through the policy), ill-conditioned near gamma = 1.
        (out["grad_mu"],) = torch.autograd.grad(mu.sum(), w)
    return {k: v.detach() for k, v in out.items()}


CASES = [(0.9, 1.0), (0.99, 1e4), (0.999, 1.0), (0.999, 1e4)]


@pytest.mark.parametrize("gamma, scale", CASES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_everything_finite(gamma, scale, dtype):
    mdp = awkward_mdp(gamma, dtype)
    grads = ["implicit", "unroll"] if gamma < 0.999 else ["implicit"]  # unroll at 0.999: 20k-step graphs
    for grad in grads:
        out = run(gamma, scale, dtype, grad)
        for name, value in out.items():
            assert value.dtype == dtype and torch.isfinite(value).all(), (grad, name)
        assert (out["policy"] >= 0).all()
        torch.testing.assert_close(out["policy"].sum(-1), torch.ones(7, dtype=dtype))
        assert out["V"][TERMINAL] == 0 and (out["mu"][TERMINAL] == 0).all()
        # The absorbing non-terminal state: V = (r + log A) / (1 - gamma), up to the solver's tolerance.
        r_abs = weights(scale, dtype) @ mdp.features[ABSORBING]
        exact = (r_abs + torch.log(torch.tensor(3.0, dtype=dtype))) / (1 - gamma)
        rel = 3 * default_tol(dtype) / (1 - gamma)
        torch.testing.assert_close(out["V"][ABSORBING], exact, rtol=rel, atol=rel)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_value_iteration_finite(dtype):
    mdp = awkward_mdp(0.999, dtype)
    hard = value_iteration(mdp, weights(1e4, dtype) @ mdp.features.T)
    assert torch.isfinite(hard.V).all() and torch.isfinite(hard.Q).all()
    torch.testing.assert_close(hard.policy.sum(-1), torch.ones(7, dtype=dtype))
    r_abs = weights(1e4, dtype) @ mdp.features[ABSORBING]
    torch.testing.assert_close(hard.V[ABSORBING], r_abs / (1 - 0.999), rtol=3 * default_tol(dtype) / (1 - 0.999), atol=0)


@pytest.mark.parametrize("gamma, scale", [(0.99, 1e4), pytest.param(0.999, 1e4, marks=pytest.mark.slow)])
def test_sparse_iterative_path_finite_and_equal_to_dense(gamma, scale):
    sparse = awkward_mdp(gamma, torch.float64, sparse=True)
    a, b = run(gamma, scale, torch.float64), run(gamma, scale, torch.float64, sparse=True)
    for name, value in b.items():
        assert torch.isfinite(value).all(), name
    for name in ("V", "policy", "mu", "grad_v"):
        torch.testing.assert_close(b[name], a[name], rtol=1e-7, atol=1e-7 * a[name].abs().max().item())
    occ = occupancy_from(sparse, b["policy"], sparse.initial, method="iterative")
    assert torch.isfinite(occ).all() and occ[UNREACHABLE] == 0 and occ[TERMINAL] == 0


def test_state_action_rewards_of_1e4_with_gamma_0999_in_float32():
    mdp = awkward_mdp(0.999, torch.float32)
    g = torch.Generator().manual_seed(1)
    r = (1e4 * (2 * torch.rand(7, 3, generator=g, dtype=torch.float32) - 1)).requires_grad_()
    res = soft_value_iteration(mdp, r, state_action=True)
    (grad,) = torch.autograd.grad((mdp.initial * res.V).sum(), r)
    assert all(torch.isfinite(x).all() for x in (res.V, res.Q, res.log_policy, grad))
    # d E_P0[V] / d r(s, a) is the discounted state-action occupancy: >= 0, total 1 / (1 - gamma) minus
    # what the terminal state absorbs.
    assert (grad >= 0).all() and grad.sum() <= 1 / (1 - 0.999) * (1 + 1e-3)


@pytest.mark.parametrize("gamma, scale", CASES)
def test_float32_close_to_float64(gamma, scale):
    out32, out64 = run(gamma, scale, torch.float32), run(gamma, scale, torch.float64)
    # Soft VI stops when a step is below tol * max|V| (tol = 1e-6 in float32), which leaves an error up
    # to gamma / (1 - gamma) times that: 1e-3 relative at gamma = 0.999.
    rel = 3 * default_tol(torch.float32) / (1 - gamma)

    def close(name, rtol):
        ref, got = out64[name], out32[name].double()
        err = (got - ref).abs().max().item() / max(ref.abs().max().item(), 1.0)
        assert err <= rtol, f"{name}: relative error {err:.3g} > {rtol:.3g}"

    close("V", rel)
    close("mu", rel)
    close("grad_v", rel)
    assert (out32["policy"].double() - out64["policy"]).abs().max() <= 1e-3
    # The second-order grad_mu only at gamma = 0.9. Nearer 1, d mu / d pi is ~ phi / (1 - gamma)^2 and
    # equal across the actions of the absorbing state; the softmax backward cancels that to float32
    # rounding, ~1e7 * 6e-8, which the adjoint solve then multiplies by 1 / (1 - gamma): at
    # gamma = 0.999 float32 gets it 30x wrong (float64 agrees with finite differences).
    if gamma == 0.9:
        close("grad_mu", 10 * rel)


@pytest.mark.parametrize("A", [1, 2])
def test_unroll_gradient_when_the_fixed_point_is_the_start(A):
    # r = -log A makes V* = 0, the iteration's start: V converges in one sweep, its derivative
    # does not (found by tests/test_properties.py). Both modes must give d sum(V) / dr =
    # 1^T (I - gamma P)^{-1} = 1^T (I + P) = (2, 2) for this T and gamma.
    T = torch.full((2, A, 2), 0.5)
    mdp = TabularMDP(T, torch.eye(2), 0.5, torch.tensor([0.5, 0.5]))
    for grad in ("implicit", "unroll"):
        r = torch.full((2,), -torch.log(torch.tensor(float(A))).item(), requires_grad=True)
        res = soft_value_iteration(mdp, r, grad=grad)
        torch.testing.assert_close(res.V, torch.zeros(2), rtol=0, atol=1e-12)
        (g,) = torch.autograd.grad(res.V.sum(), r)
        torch.testing.assert_close(g, torch.tensor([2.0, 2.0]), rtol=0, atol=1e-9)
