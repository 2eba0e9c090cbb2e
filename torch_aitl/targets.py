"""The teaching target: what an omniscient teacher knows (the expert, and the parameters to reach).

:class:`Target` is the interface; :class:`LinearTarget` (``lambda*``, a linear reward) and
:class:`NeuralTarget` (``theta*``, a reward module) implement it.

Why ``lambda*`` is not simply the expert's own parameters: some directions of ``lambda`` change
no policy. In the car world every trajectory has the same length, so a constant reward shift and
the two sum-to-one feature groups (``car1 + nocar1 = 1`` and ``ped1 + noped1 = 1`` below the top
row) are invisible to the learner. Its gradient ``mu^pi - mu^xi`` is orthogonal to those
directions, so from an initialisation in the identifiable subspace (``lambda = 0``, or a batch
MCE-IRL pre-training from 0) the learner only reaches points of that subspace, and ``lambda*``
is defined in it:

* ``expert="soft"``: the expert is the soft-optimal policy of ``lambda_true = scale * w``;
  ``lambda*`` is ``lambda_true`` projected onto the range of the Fisher matrix
  ``H = d mu^{pi_lambda} / d lambda`` at ``lambda_true`` (the span of feature-expectation
  differences). Same policy as ``lambda_true``, zero gradient, closed form.
* ``expert="optimal"``: the expert is the hard-optimal policy of ``w``; ``lambda*`` is the batch
  MCE-IRL fit to its exact feature expectations, from 0, inside Omega.
* an expert whose reward is not linear in the features (:func:`linear_target_for_expert`):
  ``lambda*`` is the batch MCE-IRL fit to it, the best linear explanation.

With ``horizon=H`` (a :class:`~torch_aitl.learners.FiniteHorizonMCEIRL` learner) every statistic is
the ``H``-step model's: the expert is the time-indexed soft-optimal policy ``(H, S, A)``, ``mu``
and values sum the first ``H`` steps, the Fisher matrix is ``d mu / d lambda`` of that model.

A reward module's ``theta*`` is not identifiable either: every ``theta`` whose reward differs
from ``R_{theta*}`` by a policy-invariant reward (:func:`shaping_free_projector`) explains the
expert equally well, and so does every ``theta`` with the same reward (network symmetries). So
:class:`NeuralTarget` also measures the distance in reward space (``reward_dist``) and without
the policy-invariant directions (``reward_dist_id``, 0 exactly when the learner's policy is
``pi*``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .config import EXPERTS, Config
from .evaluation import DENSE_LIMIT, feature_expectations, policy_reward, policy_value, solve_forward, start_occupancies
from .learners import batch_fit, batch_mce_irl, batch_mce_irl_damped, finite_horizon_stats, policy_stats
from .mdp import TabularMDP, Tensor
from .planning import soft_value_iteration, value_iteration

__all__ = [
    "Target", "LinearTarget", "NeuralTarget", "EXPERTS", "fisher_matrix", "identifiable_projector",
    "shaping_free_projector", "expert_policy_for", "make_target", "linear_target_for_expert", "make_neural_target",
    "linear_target_from_config", "check_in_ball",
]


@dataclass
class Target:
    """What every target holds.

    Attributes:
        expert_policy: ``(S, A)`` the policy demonstrations are drawn from.
        mu_expert: ``(S, d)`` the expert's feature expectations from every state.
        pi_star: ``(S, A)`` soft-optimal policy of the target parameters.
        mu_star: ``(S, d)`` its feature expectations (Fig. 2b's target).
        true_reward: ``(S,)`` the evaluation reward (the world's true reward), or ``(S, A)`` for a
            reward paid on state-action pairs (a gymnasium environment's ``E[R | s, a]``).
        expert_value: ``(S,)`` the expert's value under ``true_reward``.
    """

    expert_policy: Tensor
    mu_expert: Tensor
    pi_star: Tensor
    mu_star: Tensor
    true_reward: Tensor
    expert_value: Tensor

    @property
    def params_star(self) -> Tensor:
        """``(P,)``: the learner parameters to reach (``lambda*`` or ``theta*``)."""
        raise NotImplementedError

    def metrics(self, rewards: Tensor) -> dict[str, Tensor]:
        """Target-specific metrics of the learners' rewards ``(R, S)``: name -> ``(R,)`` (none by default)."""
        return {}


@dataclass
class LinearTarget(Target):
    """The target of a linear learner.

    Attributes:
        lam_star: ``(d,)`` target parameters (reachable; see the module docstring).
        lam_true: ``(d,)`` the expert's own parameters (``expert="soft"`` on a linear world), else ``None``.
        projector: ``(d, d)`` projector onto the identifiable subspace at the target.
    """

    lam_star: Tensor
    lam_true: Tensor | None
    projector: Tensor

    @property
    def params_star(self) -> Tensor:
        return self.lam_star


@dataclass
class NeuralTarget(Target):
    """The target of a reward module.

    Attributes:
        theta_star: ``(P,)`` the batch fit ``theta*``.
        reward_star: ``(S,)`` ``R_{theta*}``, the target in reward space.
        rho_expert: ``(K, S)`` the expert's exact occupancy ``rho^{pi^E, s}`` from each start state.
        reward_projector: ``(S, S)`` :func:`shaping_free_projector`, or ``None`` (large MDPs:
            ``reward_dist_id`` is then not reported).
    """

    theta_star: Tensor
    reward_star: Tensor
    rho_expert: Tensor
    reward_projector: Tensor | None

    @property
    def params_star(self) -> Tensor:
        return self.theta_star

    def metrics(self, rewards: Tensor) -> dict[str, Tensor]:
        diff = rewards - self.reward_star
        out = {"reward_dist": diff.norm(dim=-1)}
        if self.reward_projector is not None:  # without the directions that change no policy
            out["reward_dist_id"] = (diff @ self.reward_projector).norm(dim=-1)
        return out


def check_in_ball(lam_star: Tensor, radius: float) -> None:
    """The target must lie in Omega, else the projected learner can never reach it."""
    if lam_star.norm() > radius * (1 + 1e-9):
        raise ValueError(
            f"learner.radius: lambda* has norm {lam_star.norm():.4g} > radius {radius}; Omega must contain lambda* "
            f"(learner.radius={math.ceil(1.01 * float(lam_star.norm()))} or more)"
        )


def fisher_matrix(mdp: TabularMDP, lam: Tensor, start: Tensor | None = None, *, horizon: int | None = None) -> Tensor:
    """``(d, d)`` Jacobian ``d mu^{pi_lambda, P0} / d lambda`` (the MCE-IRL Hessian; symmetric PSD).

    Args:
        lam: ``(d,)`` parameters.
        start: ``(S,)`` start distribution (default the MDP's ``P0``).
        horizon: ``None`` (infinite) or ``H``: the ``H``-step model's feature expectations.
    """
    p0 = mdp.initial if start is None else start

    def mu_of(l: Tensor) -> Tensor:
        pol = soft_value_iteration(mdp, l @ mdp.features_masked.T, horizon=horizon).policy
        return p0 @ feature_expectations(mdp, pol, horizon=horizon)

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


def shaping_free_projector(mdp: TabularMDP, rel_tol: float | None = None) -> Tensor:
    """``(S, S)`` orthogonal projector removing the rewards that change no soft-optimal policy.

    Adding ``F(s) = Phi(s) - gamma sum_s' T(s'|s,a) Phi(s')`` to a state reward leaves every soft
    Q-value shifted by ``Phi(s)`` and the policy unchanged, provided ``F`` does not depend on
    ``a`` (``(T_a - T_b) Phi = 0``) and ``Phi = 0`` at terminal states; conversely two rewards
    with the same soft-optimal policy differ by such an ``F``. So ``||P (R_1 - R_2)||`` is 0
    exactly when ``R_1`` and ``R_2`` give the same policy: a distance in reward space that the
    non-identifiable directions do not inflate. In the car world (every action moves one row
    forward) ``F`` is any function of (lane, row) on rows 1..9 and anything on row 0 (no action
    leads there), and ``P`` keeps, for rows 1..9, half the difference between the two columns.

    Dense linear algebra on ``(A S, S)``: small MDPs only. ``rel_tol`` (default 1e-9 in float64,
    1e-4 otherwise) decides which singular values count as zero.
    """
    if rel_tol is None:
        rel_tol = 1e-9 if mdp.dtype == torch.float64 else 1e-4
    S, A = mdp.num_states, mdp.num_actions
    T = mdp.dense_transitions()
    live = mdp.nonterminal.bool()
    eye = torch.eye(S, dtype=mdp.dtype, device=mdp.device)
    # Phi with (T_a - T_0) Phi = 0 on live rows, and Phi = 0 at terminal states.
    cons = [(T[:, a] - T[:, 0])[live] for a in range(1, A)] + [eye[~live]]
    C = torch.cat(cons, dim=0)
    _, sv, Vh = torch.linalg.svd(C, full_matrices=True)
    rank = int((sv > rel_tol * sv.max().clamp_min(1e-300)).sum()) if sv.numel() else 0
    null = Vh[rank:].T  # (S, n) basis of such Phi
    F = ((eye - mdp.gamma * T[:, 0]) @ null) * mdp.nonterminal[:, None]  # (S, n) invariant rewards
    if F.shape[1] == 0:
        return torch.diag(mdp.nonterminal)
    U, sf, _ = torch.linalg.svd(F, full_matrices=False)
    U = U[:, sf > rel_tol * sf.max().clamp_min(1e-300)]
    return torch.diag(mdp.nonterminal) - U @ U.T


def expert_policy_for(mdp: TabularMDP, true_reward: Tensor, kind: str = "soft", scale: float = 10.0, *,
                      horizon: int | None = None) -> Tensor:
    """``(S, A)``: the soft-optimal policy of ``scale * true_reward`` (``"soft"``) or the hard-optimal
    policy of ``true_reward`` (``"optimal"``); ``true_reward`` is ``(S,)`` or ``(S, A)``. With
    ``horizon=H`` the soft expert's time-indexed policy ``(H, S, A)`` (the hard one is infinite-horizon only)."""
    if kind not in EXPERTS:
        raise ValueError(f"expert.kind: unknown {kind!r}; expected one of {EXPERTS}")
    sa = true_reward.dim() == 2
    if kind == "soft":
        return soft_value_iteration(mdp, scale * true_reward, state_action=sa, horizon=horizon).policy.detach()
    if horizon is not None:
        raise ValueError("expert.kind: 'optimal' is infinite-horizon only; expected 'soft' with a finite horizon")
    return value_iteration(mdp, true_reward, state_action=sa).policy


def _expert_parts(mdp: TabularMDP, expert_policy: Tensor, true_reward: Tensor, horizon: int | None = None
                  ) -> tuple[Tensor, Tensor]:
    """The expert's feature expectations ``(S, d)`` and value ``(S,)`` under ``true_reward`` ``(S,)`` or
    ``(S, A)``, in one solve (with ``horizon=H``: of its ``(H, S, A)`` policy's first ``H`` steps)."""
    if horizon is not None:
        return (feature_expectations(mdp, expert_policy, horizon=horizon),
                policy_value(mdp, expert_policy, true_reward, state_action=true_reward.dim() == 2, horizon=horizon))
    r = policy_reward(mdp, expert_policy, true_reward, state_action=true_reward.dim() == 2)
    rhs = torch.cat([mdp.features_masked, r.unsqueeze(-1)], dim=-1)
    sol = solve_forward(mdp, expert_policy, rhs)
    return sol[:, :-1], sol[:, -1]


def _linear(mdp: TabularMDP, lam_star: Tensor, expert_policy: Tensor, true_reward: Tensor, lam_true: Tensor | None,
            projector: Tensor, radius: float, horizon: int | None = None) -> LinearTarget:
    check_in_ball(lam_star, radius)
    mu_e, v_e = _expert_parts(mdp, expert_policy, true_reward, horizon)
    r_star = (lam_star @ mdp.features_masked.T).unsqueeze(0)
    star = policy_stats(mdp, r_star) if horizon is None else finite_horizon_stats(mdp, r_star, horizon=horizon)
    return LinearTarget(expert_policy=expert_policy, mu_expert=mu_e, pi_star=star.policy[0], mu_star=star.mu[0],
                        true_reward=true_reward, expert_value=v_e, lam_star=lam_star, lam_true=lam_true,
                        projector=projector)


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
    horizon: int | None = None,
) -> LinearTarget:
    """The linear learner's target when the expert's reward is linear in the features.

    Args:
        weights: ``(d,)`` true reward weights ``w``.
        expert: ``"soft"`` or ``"optimal"`` (see the module docstring).
        scale: ``lambda_true = scale * w`` for the soft expert (its sharpness).
        radius: Omega's radius; ``lambda*`` must lie inside (checked).
        fit_lr, fit_iters: batch MCE-IRL settings for ``expert="optimal"``.
        true_reward: ``(S,)`` evaluation reward (default ``<w, phi>``).
        horizon: ``None`` (infinite) or ``H`` (the ``H``-step model; soft expert only).
    """
    if expert not in EXPERTS:
        raise ValueError(f"expert.kind: unknown {expert!r}; expected one of {EXPERTS}")
    phi = mdp.features_masked
    r_true = weights @ phi.T if true_reward is None else true_reward
    lam_true = None
    if expert == "soft":
        lam_true = scale * weights
        expert_policy = soft_value_iteration(mdp, lam_true @ phi.T, horizon=horizon).policy.detach()
        P = identifiable_projector(fisher_matrix(mdp, lam_true, horizon=horizon))
        lam_star = P @ lam_true
    elif horizon is not None:
        raise ValueError("expert.kind: 'optimal' is infinite-horizon only; expected 'soft' with a finite horizon")
    else:
        expert_policy = value_iteration(mdp, r_true).policy
        starts = torch.nonzero(mdp.initial > 0).squeeze(-1)
        mu_e = feature_expectations(mdp, expert_policy)[starts]
        lam_star = batch_mce_irl(mdp, mu_e, starts, weights=mdp.initial[starts], lr=fit_lr, iters=fit_iters, radius=radius)
        P = identifiable_projector(fisher_matrix(mdp, lam_star))
    return _linear(mdp, lam_star, expert_policy, r_true, lam_true, P, radius, horizon)


def linear_target_for_expert(mdp: TabularMDP, expert_policy: Tensor, true_reward: Tensor, *,
                             radius: float = float("inf"), max_iter: int = 500, fit_lr: float | None = None,
                             fit_iters: int = 3000, horizon: int | None = None) -> LinearTarget:
    """The linear learner's target for any expert (e.g. one whose reward is not linear in ``phi``).

    ``lambda*`` is the batch MCE-IRL fit from 0 to the expert's exact feature expectations over
    ``P0``: the best linear explanation of the expert, reachable from the learner's
    initialisation. By default damped Newton to convergence (:func:`batch_mce_irl_damped`, at
    most ``max_iter`` steps, to a gradient of ``1e-9``: the optimum L-BFGS approaches, reached,
    on Taxi's 500 weights in seconds); with ``fit_lr`` projected gradient ascent inside Omega for
    ``fit_iters`` steps, as ``expert="optimal"`` of :func:`make_target` (a deterministic expert
    has no finite optimum).

    Raises:
        ValueError: ``lambda*`` lies outside Omega (``radius``).
    """
    starts = torch.nonzero(mdp.initial > 0).squeeze(-1)
    mu_e, _ = _expert_parts(mdp, expert_policy, true_reward, horizon)
    if fit_lr is None:
        lam_star = batch_mce_irl_damped(mdp, mu_e[starts], starts, weights=mdp.initial[starts], max_iter=max_iter,
                                        horizon=horizon)
    else:
        lam_star = batch_mce_irl(mdp, mu_e[starts], starts, weights=mdp.initial[starts], lr=fit_lr, iters=fit_iters,
                                 radius=radius, horizon=horizon)
    eye = torch.eye(mdp.num_features, dtype=mdp.dtype, device=mdp.device)
    return _linear(mdp, lam_star, expert_policy, true_reward, None, eye, radius, horizon)


def linear_target_from_config(cfg: Config, world, *, horizon: int | None = None) -> LinearTarget:
    """The linear learner's target for a world and the config's ``expert`` and ``learner.radius``
    (``horizon=H``: on the ``H``-step model, :func:`torch_aitl.experiment.model_horizon`)."""
    mdp, e, radius = world.mdp, cfg.expert, cfg.learner.radius
    if world.true_weights is not None:  # the expert's reward is linear in the features
        return make_target(mdp, world.true_weights, expert=e.kind, scale=e.scale, radius=radius, fit_lr=e.fit_lr,
                           fit_iters=e.fit_iters, horizon=horizon)
    true_reward = world.true_reward()
    expert = expert_policy_for(mdp, true_reward, e.kind, e.scale, horizon=horizon)
    fit = {} if e.kind == "soft" else {"fit_lr": e.fit_lr, "fit_iters": e.fit_iters}
    return linear_target_for_expert(mdp, expert, true_reward, radius=radius, horizon=horizon, **fit)


def make_neural_target(mdp: TabularMDP, reward_fn, expert_policy: Tensor, true_reward: Tensor, theta_init: Tensor, *,
                       lr: float = 1.0, iters: int = 200, optimizer: str = "lbfgs") -> NeuralTarget:
    """``theta*``: batch MCE-IRL from ``theta_init (P,)`` to the expert's exact occupancy over ``P0``.

    Start from the learner's own initialisation so that ``theta*`` is an optimum the learner can
    reach (the analogue of ``lambda*`` in the identifiable subspace; see the module docstring).
    """
    starts = torch.nonzero(mdp.initial > 0).squeeze(-1)
    rho_e = start_occupancies(mdp, expert_policy, starts)  # (K, S)
    theta_star = batch_fit(mdp, reward_fn, theta_init, mdp.initial[starts] @ rho_e, mdp.initial, lr=lr, iters=iters,
                           optimizer=optimizer)
    r_star = reward_fn(theta_star).detach()
    star = policy_stats(mdp, r_star.unsqueeze(0))
    mu_e, v_e = _expert_parts(mdp, expert_policy, true_reward)
    return NeuralTarget(expert_policy=expert_policy, mu_expert=mu_e, pi_star=star.policy[0], mu_star=star.mu[0],
                        true_reward=true_reward, expert_value=v_e, theta_star=theta_star, reward_star=r_star,
                        rho_expert=rho_e,
                        reward_projector=shaping_free_projector(mdp) if mdp.num_states <= DENSE_LIMIT else None)
