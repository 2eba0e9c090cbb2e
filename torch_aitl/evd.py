"""Expected value difference (EVD): the IRL benchmarks' measure of a learned reward.

``EVD(r_hat) = sum_s P0(s) (V^{pi*}(s) - V^{pi_hat}(s))``, both values in the *true* reward ``r``,
where ``pi*`` is optimal for ``r`` and ``pi_hat`` is optimal for the learned reward ``r_hat``
(Levine, Popovic and Koltun 2011). It is ``>= 0``, ``0`` when ``r_hat`` induces an optimal policy
for ``r`` (whatever its scale or shaping), and measures what acting on the learned reward costs,
not how close the rewards' numbers are. Optimal policies come from
:func:`~torch_aitl.planning.value_iteration` (uniform over tied actions), values from
:func:`~torch_aitl.evaluation.policy_value`.
"""

from __future__ import annotations

import torch

from .evaluation import policy_value
from .mdp import TabularMDP, Tensor
from .planning import value_iteration

__all__ = ["optimal_policy", "expected_value_difference"]


def optimal_policy(mdp: TabularMDP, reward: Tensor, *, state_action: bool = False) -> Tensor:
    """``(..., S, A)``: the optimal policy of ``reward (..., S)`` (``(..., S, A)`` with ``state_action``),
    uniform over tied actions."""
    return value_iteration(mdp, reward.detach(), state_action=state_action).policy


def expected_value_difference(
    mdp: TabularMDP,
    true_reward: Tensor,
    rewards: Tensor,
    *,
    start: Tensor | None = None,
    state_action: bool = False,
) -> Tensor:
    """EVD of learned rewards, batched over runs (module docstring).

    Args:
        mdp: the MDP (its dynamics; its features are not read).
        true_reward: ``(..., S)`` the true reward (``(..., S, A)`` with ``state_action``), e.g.
            one per run when each run has its own world on the same dynamics.
        rewards: ``(..., S)`` learned state rewards; the batch shapes broadcast with ``true_reward``'s.
        start: ``(S,)`` or ``(..., S)`` start distribution (default: the MDP's ``P0``).
        state_action: whether ``true_reward`` is a state-action reward.

    Returns:
        ``(...)`` the EVD of each learned reward.

    Raises:
        ValueError: for a learned reward or start distribution of the wrong shape.
    """
    S = mdp.num_states
    if rewards.dim() < 1 or rewards.shape[-1] != S:
        raise ValueError(f"rewards: expected (..., S) = (..., {S}) learned state rewards, got {tuple(rewards.shape)}")
    start = mdp.initial if start is None else start
    if start.shape[-1:] != (S,):
        raise ValueError(f"start: expected (..., S) = (..., {S}), got {tuple(start.shape)}")
    true_reward = true_reward.detach()
    pi_star = optimal_policy(mdp, true_reward, state_action=state_action)
    pi_hat = optimal_policy(mdp, rewards)
    batch = torch.broadcast_shapes(rewards.shape[:-1], true_reward.shape[:-2 if state_action else -1])
    r = true_reward.expand(*batch, *true_reward.shape[-2 if state_action else -1:])
    v_star = policy_value(mdp, pi_star, true_reward, state_action=state_action)
    v_hat = policy_value(mdp, pi_hat.expand(*batch, S, mdp.num_actions), r, state_action=state_action)
    return ((v_star - v_hat) * start).sum(-1)
