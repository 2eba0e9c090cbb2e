"""Soft (maximum-causal-entropy) value iteration and hard value iteration, batched and differentiable.

Soft Bellman equations (Ziebart 2010, the paper's eq. 2), for state rewards ``r(s)`` or
state-action rewards ``r(s, a)``::

    Q(s, a) = r(s, a) + gamma * sum_s' T(s'|s,a) V(s')
    V(s)    = logsumexp_a Q(s, a)          (V = 0 at terminal states)
    pi(a|s) = exp(Q(s, a) - V(s))

Gradients w.r.t. the reward, two ways (``grad=``):

* ``"unroll"``: autograd through every iteration (memory grows with the iteration count);
* ``"implicit"``: a custom autograd Function. At the fixed point ``V = f(V, r)``,
  ``dV/dr = (I - gamma P_pi)^{-1} df/dr`` with ``df_s/dr(s, a) = pi(a|s)``, so the backward pass
  solves one adjoint system ``u = g + gamma P_pi^T u`` (dense or iterative, see
  :mod:`torch_aitl.evaluation`): exact, and memory independent of the iteration count.

``Q``, ``policy`` and ``log_policy`` are one ordinary (differentiable) Bellman backup of the
fixed-point ``V``, so they get correct gradients in both modes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .evaluation import ConvergenceError, _report, default_tol, solve_transposed
from .mdp import TabularMDP, Tensor

__all__ = ["SoftVIResult", "soft_value_iteration", "value_iteration", "soft_bellman_backup", "ConvergenceError"]


@dataclass
class SoftVIResult:
    """Output of :func:`soft_value_iteration`.

    Attributes:
        V: ``(..., S)`` soft state values (``log Z_s``).
        Q: ``(..., S, A)`` soft action values (``log Z_{a|s}``).
        policy: ``(..., S, A)`` the soft-optimal policy ``exp(Q - V)``.
        log_policy: ``(..., S, A)`` its log, computed stably.
        iterations: number of Bellman backups run.
    """

    V: Tensor
    Q: Tensor
    policy: Tensor
    log_policy: Tensor
    iterations: int


def _state_action_reward(mdp: TabularMDP, reward: Tensor, state_action: bool) -> Tensor:
    """Validate ``reward`` and return the masked ``(..., S, A)`` state-action reward."""
    if not isinstance(reward, Tensor):
        reward = torch.as_tensor(reward, dtype=mdp.dtype, device=mdp.device)
    S, A = mdp.num_states, mdp.num_actions
    if state_action:
        if reward.dim() < 2 or reward.shape[-2:] != (S, A):
            raise ValueError(f"reward: with state_action=True expected shape (..., S, A) = (..., {S}, {A}), got {tuple(reward.shape)}")
        r = reward
    else:
        if reward.dim() < 1 or reward.shape[-1] != S:
            raise ValueError(
                f"reward: expected shape (..., S) = (..., {S}) (pass state_action=True for (..., S, A)), got {tuple(reward.shape)}"
            )
        r = reward.unsqueeze(-1).expand(*reward.shape, A)
    if not reward.is_floating_point():
        raise TypeError(f"reward: expected a floating tensor, got {reward.dtype}")
    if not torch.isfinite(reward).all():
        raise ValueError("reward: contains NaN or inf")
    return r * mdp.nonterminal[:, None]


def soft_bellman_backup(mdp: TabularMDP, r_sa: Tensor, V: Tensor) -> tuple[Tensor, Tensor]:
    """One soft Bellman backup. Args: ``r_sa (..., S, A)``, ``V (..., S)``. Returns ``(Q, V_new)``."""
    Q = r_sa + mdp.gamma * mdp.expect_next(V)
    V_new = torch.logsumexp(Q, dim=-1) * mdp.nonterminal
    return Q, V_new


def _fixed_point(mdp: TabularMDP, r_sa: Tensor, tol: float, max_iter: int, on_nonconvergence: str) -> tuple[Tensor, int]:
    # Differentiable when called with grad enabled (grad="unroll"); the stopping test is not.
    V = torch.zeros(r_sa.shape[:-1], dtype=r_sa.dtype, device=r_sa.device)
    for it in range(1, max_iter + 1):
        _, V_new = soft_bellman_backup(mdp, r_sa, V)
        step = (V_new - V).detach().abs().amax()
        V = V_new
        if step <= tol * V.detach().abs().amax().clamp_min(1.0):
            return V, it
    _report(
        f"soft value iteration did not converge: tol={tol} not reached within max_iter={max_iter} iterations "
        f"(last step {step.item():.3g}); raise max_iter or tol",
        on_nonconvergence,
    )
    return V, max_iter


class _ImplicitSoftVI(torch.autograd.Function):
    """``V*(r)`` with the implicit-function-theorem backward (adjoint solve at the fixed point)."""

    @staticmethod
    def forward(ctx, r_sa, mdp, tol, max_iter, on_nonconvergence, adjoint_method):
        with torch.no_grad():
            V, iters = _fixed_point(mdp, r_sa, tol, max_iter, on_nonconvergence)
            Q, _ = soft_bellman_backup(mdp, r_sa, V)
            policy = torch.softmax(Q, dim=-1)
        ctx.mdp, ctx.tol, ctx.method = mdp, tol, adjoint_method
        ctx.save_for_backward(policy)
        ctx.iters = iters
        return V, torch.tensor(iters)

    @staticmethod
    def backward(ctx, grad_V, _grad_iters):
        (policy,) = ctx.saved_tensors
        mdp = ctx.mdp
        u = solve_transposed(mdp, policy, grad_V * mdp.nonterminal, method=ctx.method, tol=ctx.tol)
        grad_r = policy * (u * mdp.nonterminal).unsqueeze(-1)
        return grad_r, None, None, None, None, None


def soft_value_iteration(
    mdp: TabularMDP,
    reward: Tensor,
    *,
    state_action: bool = False,
    tol: float | None = None,
    max_iter: int = 100_000,
    grad: str = "implicit",
    on_nonconvergence: str = "raise",
    adjoint_method: str = "auto",
) -> SoftVIResult:
    """Soft value iteration for one or many rewards at once.

    Args:
        mdp: the MDP.
        reward: ``(S,)`` or batched ``(B, ..., S)`` state rewards; with ``state_action=True``,
            ``(..., S, A)`` state-action rewards. The flag, not the shape, decides.
        state_action: whether ``reward`` is indexed by ``(s, a)``.
        tol: relative stopping tolerance on ``max |V_{k+1} - V_k|`` (default 1e-12 in float64,
            1e-6 otherwise), scaled by ``max(1, max |V|)`` so large rewards stop too.
        max_iter: iteration budget.
        grad: ``"implicit"`` (adjoint solve at the fixed point) or ``"unroll"`` (autograd through
            the iterations).
        on_nonconvergence: ``"raise"`` (:class:`ConvergenceError`), ``"warn"`` or ``"ignore"``.
        adjoint_method: solver for the implicit backward (``"auto"``, ``"dense"``, ``"iterative"``).

    Returns:
        :class:`SoftVIResult` with ``V (..., S)``, ``Q``, ``policy``, ``log_policy`` ``(..., S, A)``.
    """
    if grad not in ("implicit", "unroll"):
        raise ValueError(f"grad: expected 'implicit' or 'unroll', got {grad!r}")
    if max_iter < 1:
        raise ValueError(f"max_iter: expected >= 1, got {max_iter}")
    r_sa = _state_action_reward(mdp, reward, state_action)
    if r_sa.dtype != mdp.dtype:
        raise TypeError(f"reward: dtype {r_sa.dtype} differs from the MDP's {mdp.dtype}; convert one of them")
    tol = default_tol(r_sa.dtype) if tol is None else float(tol)
    if grad == "implicit":
        V, iters = _ImplicitSoftVI.apply(r_sa, mdp, tol, max_iter, on_nonconvergence, adjoint_method)
        iters = int(iters)
    else:
        V, iters = _fixed_point(mdp, r_sa, tol, max_iter, on_nonconvergence)
    Q, _ = soft_bellman_backup(mdp, r_sa, V)
    log_policy = torch.log_softmax(Q, dim=-1)
    return SoftVIResult(V=V, Q=Q, policy=log_policy.exp(), log_policy=log_policy, iterations=iters)


def value_iteration(
    mdp: TabularMDP,
    reward: Tensor,
    *,
    state_action: bool = False,
    tol: float | None = None,
    max_iter: int = 100_000,
    on_nonconvergence: str = "raise",
) -> SoftVIResult:
    """Hard (optimal) value iteration: ``V = max_a Q``; ``policy`` is uniform over the argmax ties.

    Same shapes as :func:`soft_value_iteration`; ``log_policy`` is ``-inf`` off the argmax.
    Not differentiable (the optimal policy is piecewise constant in the reward).
    """
    r_sa = _state_action_reward(mdp, reward, state_action).detach()
    tol = default_tol(r_sa.dtype) if tol is None else float(tol)
    V = torch.zeros(r_sa.shape[:-1], dtype=r_sa.dtype, device=r_sa.device)
    for it in range(1, max_iter + 1):
        Q = r_sa + mdp.gamma * mdp.expect_next(V)
        V_new = Q.amax(-1) * mdp.nonterminal
        step = (V_new - V).abs().amax()
        V = V_new
        if step <= tol * V.abs().amax().clamp_min(1.0):
            break
    else:
        _report(f"value iteration did not converge within max_iter={max_iter}", on_nonconvergence)
    Q = r_sa + mdp.gamma * mdp.expect_next(V)
    scale = Q.abs().amax(-1, keepdim=True).clamp_min(1.0)
    best = Q >= Q.amax(-1, keepdim=True) - 1e-9 * scale
    policy = best.to(Q.dtype) / best.sum(-1, keepdim=True)
    return SoftVIResult(V=V, Q=Q, policy=policy, log_policy=policy.log(), iterations=it)
