"""The teaching target: the expert policy and the reachable target parameters ``lambda*``.

NOTES.md, note 1: some directions of lambda change no policy (in the car world a constant
reward shift, and the two sum-to-one feature groups, because every trajectory has the same
length). The learner's gradient ``mu^pi - mu^xi`` is orthogonal to them, so from an
initialisation in the identifiable subspace (lambda = 0, or a batch MCE-IRL pre-training from
0) the learner can only reach points of that subspace. ``lambda*`` is therefore defined in it:

* ``expert="soft"``: the expert is the soft-optimal policy of ``lambda_true = scale * w``;
  ``lambda*`` is ``lambda_true`` projected onto the range of the Fisher matrix
  ``H = d mu^{pi_lambda} / d lambda`` at ``lambda_true`` (the span of feature-expectation
  differences). Same policy as ``lambda_true``, zero gradient, closed form.
* ``expert="optimal"``: the expert is the hard-optimal policy of ``w`` (Table 1); ``lambda*`` is
  the batch MCE-IRL fit to its exact feature expectations, from 0, inside Omega.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .evaluation import feature_expectations, solve_forward
from .learners import batch_mce_irl, policy_stats
from .mdp import TabularMDP, Tensor
from .planning import soft_value_iteration, value_iteration

EXPERTS = ("soft", "optimal")


@dataclass
class TeachingTarget:
    """What an omniscient teacher knows.

    Attributes:
        lam_star: ``(d,)`` target parameters (reachable; see the module docstring).
        expert_policy: ``(S, A)`` the policy demonstrations are drawn from.
        mu_expert: ``(S, d)`` the expert's feature expectations from every state.
        pi_star: ``(S, A)`` soft-optimal policy of ``lambda*``.
        mu_star: ``(S, d)`` its feature expectations (Fig. 2b's target).
        true_reward: ``(S,)`` the evaluation reward (Table 1).
        expert_value: ``(S,)`` the expert's value under ``true_reward``.
        lam_true: ``(d,)`` the expert's own parameters (``expert="soft"``), else ``None``.
        projector: ``(d, d)`` projector onto the identifiable subspace at the target.
    """

    lam_star: Tensor
    expert_policy: Tensor
    mu_expert: Tensor
    pi_star: Tensor
    mu_star: Tensor
    true_reward: Tensor
    expert_value: Tensor
    lam_true: Tensor | None
    projector: Tensor


def fisher_matrix(mdp: TabularMDP, lam: Tensor, start: Tensor | None = None) -> Tensor:
    """``(d, d)`` Jacobian ``d mu^{pi_lambda, P0} / d lambda`` (the MCE-IRL Hessian; symmetric PSD).

    Args:
        lam: ``(d,)`` parameters.
        start: ``(S,)`` start distribution (default the MDP's ``P0``).
    """
    p0 = mdp.initial if start is None else start

    def mu_of(l: Tensor) -> Tensor:
        pol = soft_value_iteration(mdp, l @ mdp.features_masked.T).policy
        return p0 @ feature_expectations(mdp, pol)

    H = torch.autograd.functional.jacobian(mu_of, lam.detach().clone())
    return 0.5 * (H + H.T)


def identifiable_projector(H: Tensor, rel_tol: float | None = None) -> Tensor:
    """``(d, d)`` orthogonal projector onto the range of the PSD matrix ``H``.

    Eigenvalues below ``rel_tol`` times the largest count as zero; the default follows the
    dtype's round-off (1e-9 in float64, 1e-4 in float32, where the null directions' eigenvalues
    come out at ~1e-6 rather than ~1e-16).
    """
    if rel_tol is None:
        rel_tol = 1e-9 if H.dtype == torch.float64 else 1e-4
    evals, evecs = torch.linalg.eigh(H)
    keep = evals > rel_tol * evals.abs().max().clamp_min(1e-300)
    U = evecs[:, keep]
    return U @ U.T


def make_target(
    mdp: TabularMDP,
    weights: Tensor,
    *,
    expert: str = "soft",
    scale: float = 10.0,
    radius: float = float("inf"),
    fit_lr: float = 0.5,
    fit_iters: int = 3000,
    true_reward: Tensor | None = None,
) -> TeachingTarget:
    """Build the teaching target for linear learners.

    Args:
        weights: ``(d,)`` true reward weights ``w`` (Table 1, normalised).
        expert: ``"soft"`` or ``"optimal"`` (see the module docstring).
        scale: ``lambda_true = scale * w`` for the soft expert (its sharpness).
        radius: Omega's radius; ``lambda*`` must lie inside (checked).
        fit_lr, fit_iters: batch MCE-IRL settings for ``expert="optimal"``.
        true_reward: ``(S,)`` evaluation reward (default ``<w, phi>``).
    """
    if expert not in EXPERTS:
        raise ValueError(f"expert.kind: unknown {expert!r}; expected one of {EXPERTS}")
    phi = mdp.features_masked
    r_true = weights @ phi.T if true_reward is None else true_reward
    lam_true = None
    if expert == "soft":
        lam_true = scale * weights
        expert_policy = soft_value_iteration(mdp, lam_true @ phi.T).policy.detach()
        P = identifiable_projector(fisher_matrix(mdp, lam_true))
        lam_star = P @ lam_true
    else:
        expert_policy = value_iteration(mdp, r_true).policy
        starts = torch.nonzero(mdp.initial > 0).squeeze(-1)
        mu_e = feature_expectations(mdp, expert_policy)[starts]
        lam_star = batch_mce_irl(mdp, mu_e, starts, weights=mdp.initial[starts], lr=fit_lr, iters=fit_iters, radius=radius)
        P = identifiable_projector(fisher_matrix(mdp, lam_star))
    if lam_star.norm() > radius * (1 + 1e-9):
        raise ValueError(
            f"learner.radius: lambda* has norm {lam_star.norm():.4g} > radius {radius}; Omega must contain lambda*"
        )
    # The expert's feature expectations and value in one solve.
    rhs = torch.cat([phi, (r_true * mdp.nonterminal).unsqueeze(-1)], dim=-1)
    sol = solve_forward(mdp, expert_policy, rhs)
    star = policy_stats(mdp, (lam_star @ phi.T).unsqueeze(0))
    return TeachingTarget(
        lam_star=lam_star, expert_policy=expert_policy, mu_expert=sol[:, :-1], pi_star=star.policy[0],
        mu_star=star.mu[0], true_reward=r_true, expert_value=sol[:, -1], lam_true=lam_true, projector=P,
    )
