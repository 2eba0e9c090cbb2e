"""The causal log-likelihood of demonstrations, the quantity MCE-IRL maximises (paper eq. 1).

For a trajectory ``xi`` from ``s_0``, ``L(xi) = sum_tau gamma^tau log pi_lambda(a_tau | s_tau)``
(``pi_tau`` for a time-indexed policy of ``horizon=H``: then ``V_soft`` below is the ``H``-step
``V_0`` and ``mu`` the ``H``-step feature expectations, and the identity holds at ``gamma = 1`` too).
With deterministic transitions and a trajectory that ends in a terminal state it telescopes to
``<lambda, mu^xi> - V_soft(s_0)``, so ``grad_lambda L = mu^xi - mu^{pi_lambda, s_0}``: the
learner's closed-form gradient (``grad V_soft(s_0) = mu^{pi_lambda, s_0}``, the implicit gradient
of soft value iteration). With stochastic transitions the identity holds in expectation, which
:func:`expected_causal_log_likelihood` computes exactly.
"""

from __future__ import annotations

import torch

from .demonstrations import Demonstrations
from .evaluation import check_policy, finite_horizon_occupancy, occupancy_from
from .mdp import TabularMDP, Tensor

__all__ = ["causal_log_likelihood", "expected_causal_log_likelihood"]


def causal_log_likelihood(log_policy: Tensor, demos: Demonstrations, gamma: float, *,
                          horizon: int | None = None) -> Tensor:
    """Discounted causal log-likelihood of each trajectory, ``sum_tau gamma^tau log pi_tau(a_tau | s_tau)``.

    Args:
        log_policy: ``(..., S, A)`` log-probabilities (e.g. ``soft_value_iteration(...).log_policy``),
            the leading axes a batch of policies; with ``horizon=H`` a time-indexed
            ``(..., H, S, A)`` one (``soft_value_iteration(..., horizon=H).log_policy``), step ``tau``
            scored by ``log_policy[..., tau, :, :]``. The time axis is read as time only when
            ``horizon`` says so.
        demos: ``N`` trajectories (with ``horizon=H``, of at most ``H`` steps).
        gamma: discount in ``[0, 1]``.
        horizon: ``None`` for a stationary policy, else the length ``H`` of the time axis.

    Returns:
        ``(..., N)``.

    Raises:
        ValueError: for a log-policy whose shape does not match ``horizon`` (naming both), or
            trajectories longer than ``horizon``.
    """
    mask = demos.mask
    s = demos.states[:, :-1].clamp_min(0)
    a = demos.actions.clamp_min(0)
    if horizon is None:
        if log_policy.dim() < 2:
            raise ValueError(f"log_policy: expected a stationary (..., S, A) log-policy, got {tuple(log_policy.shape)}")
        lp = log_policy[..., s, a]  # (..., N, H)
    else:
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon: expected a positive number of steps (or None), got {horizon!r}")
        if log_policy.dim() < 3 or log_policy.shape[-3] != horizon:
            raise ValueError(f"log_policy: with horizon={horizon} expected a time-indexed (..., H, S, A) log-policy with "
                             f"H = {horizon}, got {tuple(log_policy.shape)}")
        if demos.horizon > horizon:
            raise ValueError(f"demos: trajectories of up to {demos.horizon} steps, longer than the log-policy's horizon "
                             f"H = {horizon}")
        t = torch.arange(demos.horizon, device=s.device).expand_as(s)
        lp = log_policy[..., t, s, a]  # (..., N, H)
    disc = gamma ** torch.arange(demos.horizon, dtype=log_policy.dtype, device=log_policy.device)
    # Padding points at (0, 0), which may be -inf under a hard policy: select, since -inf * 0 is NaN.
    return torch.where(mask, lp * disc, torch.zeros((), dtype=lp.dtype, device=lp.device)).sum(-1)


def expected_causal_log_likelihood(
    mdp: TabularMDP, log_policy: Tensor, expert_policy: Tensor, start: Tensor, *, horizon: int | None = None,
) -> Tensor:
    """``E_{xi ~ (pi^E, M), s_0 ~ start}[L(xi)] = sum_{s,a} rho^E(s) pi^E(a|s) log pi(a|s)``.

    Exact (no sampling): the expectation under the expert's discounted occupancy. With
    ``horizon=H``, ``sum_{t<H} gamma^t sum_{s,a} D^E_t(s) pi^E_t(a|s) log pi_t(a|s)`` for
    time-indexed policies, ``D^E_t`` the expert's state distribution at step ``t``.

    Args:
        log_policy: ``(..., S, A)`` learner log-policy; ``(..., H, S, A)`` with ``horizon=H``.
        expert_policy: ``(S, A)`` or ``(..., S, A)``; ``(..., H, S, A)`` with ``horizon=H``.
        start: ``(S,)`` start distribution (one-hot for a single start state).

    Returns:
        ``(...)``.
    """
    check_policy(mdp, log_policy, horizon, "log_policy")
    check_policy(mdp, expert_policy, horizon, "expert_policy")
    # 0 * log(0) terms: where the expert never acts the learner's log-prob does not count.
    weighted = torch.where(expert_policy > 0, expert_policy * log_policy, torch.zeros_like(log_policy))
    if horizon is None:
        rho = occupancy_from(mdp, expert_policy, start)  # (..., S)
        return (rho.unsqueeze(-1) * weighted).sum((-2, -1))
    D = finite_horizon_occupancy(mdp, expert_policy, start)[..., :-1, :] * mdp.nonterminal  # (..., H, S)
    disc = mdp.gamma ** torch.arange(int(horizon), dtype=D.dtype, device=D.device)
    return ((disc.unsqueeze(-1) * D).unsqueeze(-1) * weighted).sum((-3, -2, -1))
