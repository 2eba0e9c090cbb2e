"""MCE-IRL learners, batched over runs: the :class:`Learner` interface and its two implementations.

* :class:`SequentialMCEIRL`: Algorithm 2 with a linear reward ``R(s) = <lambda, phi(s)>``,
  ``lambda_{t+1} = Proj_Omega[lambda_t - eta_t (mu^{pi_t, s_{t,0}} - mu^{xi_t})]``, ``R`` runs as
  one ``(R, d)`` parameter tensor (Omega: the L2 ball of radius ``r``, :func:`project_ball`).
* :class:`NeuralMCEIRL`: the same algorithm for any reward module ``R_theta(phi(s))``
  (:mod:`torch_aitl.rewards`) with flat parameters ``theta (R, P)``. With ``J = dR_theta/dtheta``
  ``(S, P)`` and discounted state occupancies ``rho (S,)``, the causal log-likelihood's gradient
  is ``J^T (rho^xi - rho^{pi_theta, s_0})`` (for the linear reward ``J = phi`` and this is
  ``mu^xi - mu^{pi, s_0}``), so each step is one VJP for all runs.

Batch MCE-IRL (paper eq. 1 and 3), used to pre-train a learner's initial skills and to fit the
teacher's target: :func:`batch_mce_irl`, :func:`batch_mce_irl_newton` (to convergence, batched
over runs, the default) / :func:`batch_mce_irl_lbfgs` (linear) and
:func:`batch_fit` (a reward module); :func:`pretrain` draws what both fit to. Two loops serve
every caller: :func:`projected_ascent` (projected gradient steps, batched over runs) and
:func:`maximise` (``torch.optim``'s L-BFGS, Adam or SGD, a row per iteration), which
:func:`batch_mce_irl_lbfgs`, :func:`batch_fit` and :func:`torch_aitl.fit.fit_reward` call;
Newton's method is :func:`batch_mce_irl_newton` / :func:`batch_mce_irl_damped`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import torch

from .config import BATCH_METHODS, FIT_OPTIMIZERS, OPTIMIZERS, SCHEDULES
from .demonstrations import Demonstrations, discounted_feature_counts, sample_trajectories
from .evaluation import (
    choose_method, feature_expectations, occupancy_from, policy_reward, policy_value, solve_forward, solver_plan,
)
from .layers import soft_evaluate
from .linsolve import KeptFactors
from .mdp import TabularMDP, Tensor
from .planning import soft_value_iteration

__all__ = [
    "Learner", "SequentialMCEIRL", "NeuralMCEIRL", "PolicyStats", "policy_stats", "project_ball", "learning_rate",
    "check_rate", "SCHEDULES", "OPTIMIZERS", "FIT_OPTIMIZERS", "batch_mce_irl", "batch_mce_irl_lbfgs",
    "batch_mce_irl_newton", "batch_mce_irl_damped", "projected_ascent",
    "mce_log_likelihood", "dual_objective", "batch_fit", "maximise", "Maximised", "autograd_loss", "STOPS",
    "adam_step", "pretrain", "expert_samples",
    "pretrain_linear", "pretrain_neural", "batch_groups", "refresh_together", "LBFGS_OPTIONS", "LinearWarmStart",
    "extrapolate_values", "BATCH_METHODS", "FitDiverged", "FiniteHorizonMCEIRL", "finite_horizon_stats",
]

#: The batch MCE-IRL optimisers, one list for every caller (:func:`batch_mce_irl`'s ``method``).
#: Parameter norm past which a batch fit is taken to diverge (its optimum lies at infinity).
DIVERGED_NORM = 1e6


class FitDiverged(ValueError):
    """A batch MCE-IRL fit whose parameters grew without bound or became non-finite."""


def _check_params(lam: Tensor, it: int, fit: str) -> None:
    """Raise :class:`FitDiverged` naming the fit, the iteration and the norm once ``lam (..., d)``
    leaves ``DIVERGED_NORM`` or is not finite (before soft VI would fail on the reward)."""
    norm = lam.norm(dim=-1).amax() if lam.numel() else lam.new_zeros(())
    if not bool(torch.isfinite(norm)) or float(norm) > DIVERGED_NORM:
        raise FitDiverged(
            f"{fit}: diverged at iteration {it}: the parameters' norm is {float(norm):.3g} (limit {DIVERGED_NORM:g}); no "
            "reward of this form matches the demonstrations' feature counts (e.g. sampled counts that no policy has); "
            "use a smaller step, a finite radius, or regularise")


def _horizon_mu(mdp: TabularMDP, lam: Tensor, horizon: int) -> tuple[Tensor, Tensor]:
    """``(V_0 (R, S), mu (R, S, d))`` of the ``horizon``-step soft-optimal policy of ``lam (R, d)``."""
    with torch.no_grad():
        sv = soft_value_iteration(mdp, lam @ mdp.features_masked.T, horizon=horizon)
        return sv.V[..., 0, :], feature_expectations(mdp, sv.policy, horizon=horizon)


def project_ball(lam: Tensor, radius: float) -> Tensor:
    """Project each row of ``lam (..., d)`` onto ``{||x||_2 <= radius}``."""
    norm = lam.norm(dim=-1, keepdim=True)
    return lam * torch.clamp(radius / norm.clamp_min(1e-300), max=1.0)


def learning_rate(schedule: str, eta: float, t: int, *, warmup_steps: int = 0, warmup_eta: float = 0.5) -> float:
    """``eta_t`` at step ``t >= 1``: ``constant`` ``eta``, ``inv_sqrt`` ``eta / sqrt(t)``, ``inv_t`` ``eta / t``,
    ``warmup`` ``warmup_eta / sqrt(t)`` for ``t <= warmup_steps``, then the constant ``eta``."""
    if schedule == "constant":
        return eta
    if schedule == "inv_sqrt":
        return eta / math.sqrt(t)
    if schedule == "inv_t":
        return eta / t
    if schedule == "warmup":
        return warmup_eta / math.sqrt(t) if t <= warmup_steps else eta
    raise ValueError(f"learner.schedule: unknown {schedule!r}; expected one of {SCHEDULES}")


def check_rate(eta: float, schedule: str, *, key: str = "learner.eta") -> None:
    """The one check of a learning rate and its schedule (``key`` names the config entry)."""
    if not (isinstance(eta, (int, float)) and math.isfinite(eta) and eta > 0):
        raise ValueError(f"{key}: expected a positive finite learning rate, got {eta}")
    if schedule not in SCHEDULES:
        raise ValueError(f"learner.schedule: unknown {schedule!r}; expected one of {SCHEDULES}")


@dataclass
class PolicyStats:
    """What the learner's current policy implies, for every run at once.

    Attributes:
        policy: ``(R, S, A)`` soft-optimal policy of the current reward.
        mu: ``(R, S, d)`` feature expectations ``mu^{pi_t, s}`` from every state.
        value: ``(R, S)`` plain value of the policy under the evaluation reward (if given).
        V: ``(R, S)`` the soft values the policy came from, on an MDP with cycles (the warm start of
            the next solve for a nearby reward: ``policy_stats(..., init=V)``); ``None`` where the
            solve is exact and needs none (bounded depth).
        factors: on an MDP with cycles whose solver factorises (:func:`~torch_aitl.evaluation.solver_plan`),
            the kept factorisations (:class:`~torch_aitl.linsolve.KeptFactors`, one per run) that the
            next solve for a nearby reward reuses (``policy_stats(..., prev=stats)``); else ``None``.
    """

    policy: Tensor
    mu: Tensor
    value: Tensor | None
    V: Tensor | None = None
    factors: KeptFactors | None = None

    def solution(self) -> Tensor:
        """``(R, S, d [+1])``: ``mu`` with the value as a last column (if any), as one solve gives them."""
        return self.mu if self.value is None else torch.cat([self.mu, self.value.unsqueeze(-1)], dim=-1)

    def rows(self, lo: int, hi: int) -> "PolicyStats":
        """The statistics of runs ``lo .. hi - 1``."""
        return PolicyStats(self.policy[lo:hi], self.mu[lo:hi], None if self.value is None else self.value[lo:hi],
                           None if self.V is None else self.V[lo:hi],
                           None if self.factors is None else self.factors.rows(lo, hi))


def policy_stats(mdp: TabularMDP, reward: Tensor, eval_reward: Tensor | None = None, *,
                 init: Tensor | None = None, prev: PolicyStats | None = None, method: str = "auto",
                 reuse: bool | str = True) -> PolicyStats:
    """Soft VI on ``reward (R, S)``, then ``mu`` (and the value under ``eval_reward``) in one solve.

    ``eval_reward`` is ``(S,)``, or ``(S, A)`` for a reward paid on state-action pairs (its
    per-state expectation then depends on each run's policy). How it is solved is
    :func:`~torch_aitl.evaluation.solver_plan`'s: on a sparse MDP of bounded depth (the car world)
    with a state reward both run as one fused pass (:func:`torch_aitl.layers.soft_evaluate`);
    otherwise ``soft_value_iteration`` then one solve for ``mu`` and the value. Where the plan
    keeps factorisations, that solve factorises the final policy's ``I - gamma P_pi`` and the
    factorisations are returned (``factors``). The results are constants either way (no autograd graph).

    ``init``: ``(R, S)`` soft values to start soft VI from on an MDP with cycles, e.g. the ``V`` of
    the previous call for a nearby reward, extrapolated. ``prev``: that call's statistics: with
    ``init``, its kept factorisations then carry Newton's linear solves (``soft_value_iteration``'s
    ``factors``; they are updated in place). The result is the same fixed point to soft VI's
    tolerance; a ``V`` that already solves ``reward`` to tolerance is returned unchanged, and the
    final factorisation and ``mu`` are then the same numbers whatever ``prev`` was (each call ends
    by factorising its final policy), so re-solving from a saved ``V`` reproduces the saved
    statistics exactly. Ignored (``None`` or a shape other than ``V``'s) where the solve is exact.

    ``method``: the policy-evaluation solver (:data:`~torch_aitl.evaluation.METHODS`; ``"auto"``:
    the plan's); ``reuse``: ``True`` keeps factorisations where the plan measured it pays,
    ``"always"`` wherever the solver factorises, ``False`` nowhere (each solve from scratch but
    for ``init``: the baseline the kept ones are measured against).
    """
    rhs = mdp.features_masked
    state_action = eval_reward is not None and eval_reward.dim() == 2
    if eval_reward is not None and not state_action:
        rhs = torch.cat([rhs, (eval_reward * mdp.nonterminal).unsqueeze(-1).to(rhs.dtype)], dim=-1).detach()
    batched = isinstance(reward, Tensor) and reward.dim() == 2
    plan = solver_plan(mdp, method=method, batch=reward.shape[0] if batched else 1, state_reward=not state_action,
                       reuse=reuse)
    if (plan.fused and isinstance(reward, Tensor) and reward.dtype == mdp.dtype and reward.device == mdp.device):
        policy, sol = soft_evaluate(mdp, reward.detach(), rhs)
        V = factors = None
    else:
        cyclic = mdp.depth is None
        if init is not None and (not cyclic or tuple(init.shape) != tuple(reward.shape)):
            init = None
        factors = None
        if (init is not None and prev is not None and prev.factors is not None and batched
                and prev.factors.runs == reward.shape[0] and prev.factors.method == plan.keep):
            factors = prev.factors
        sv = soft_value_iteration(mdp, reward, init=init, factors=factors, linear_method=plan.newton_linear)
        policy, V = sv.policy.detach(), (sv.V.detach() if cyclic else None)
        if state_action:
            r_pi = policy_reward(mdp, policy, eval_reward.detach(), state_action=True)  # (R, S)
            rhs = torch.cat([rhs.expand(*r_pi.shape, rhs.shape[-1]), r_pi.unsqueeze(-1)], dim=-1)
        if factors is not None:  # the final policy's factorisation: mu exactly, and the next solve's
            factors.refactor(None, policy)
            sol = factors.solve(None, rhs.expand(*policy.shape[:-1], rhs.shape[-1]).contiguous())
        elif cyclic and plan.keep is not None and batched:
            factors = KeptFactors(mdp, plan.keep, policy)  # the final policy's: exact, and kept
            sol = factors.solve(None, rhs.expand(*policy.shape[:-1], rhs.shape[-1]).contiguous())
        else:
            sol = solve_forward(mdp, policy, rhs, method=plan.linear)  # (R, S, d [+1])
    d = mdp.num_features
    return PolicyStats(policy, sol[..., :d], sol[..., d] if eval_reward is not None else None, V, factors)


def extrapolate_values(stats: PolicyStats, step: Tensor) -> Tensor:
    """``(R, S)``: ``V + mu step``, the soft values of linear rewards whose parameters moved by ``step
    (R, d)`` since ``stats``, to first order (``dV_soft(s) / d lambda = mu^{pi, s}``): the warm start
    of the next soft VI, what one Newton step from ``V`` would add without its linear solve."""
    return stats.V + torch.einsum("rsd,rd->rs", stats.mu, step)


class LinearWarmStart:
    """:func:`policy_stats` of a sequence of nearby linear rewards ``lam @ phi^T``, each soft VI
    warm-started from the last solve extrapolated to first order, ``V + mu (lam - lam_last)``
    (``dV_soft / d lambda = mu``), and reusing the last solve's kept factorisations (:func:`policy_stats`'s
    ``prev``): for a caller that solves for slowly moving parameters (an estimate refitted every
    step, gradient ascent). Nothing changes where the solve is exact
    (bounded depth). :meth:`state_dict` / :meth:`load_state_dict` carry the last solve so that a
    resumed sequence continues from the very same numbers (re-solving from a saved ``V`` returns it).
    """

    def __init__(self, mdp: TabularMDP) -> None:
        self.mdp = mdp
        self.lam: Tensor | None = None  # (R, d): the parameters of the last solve
        self.stats: PolicyStats | None = None

    def guess(self, lam: Tensor) -> Tensor | None:
        """``(R, S)``: the warm start for ``lam (R, d)``, or ``None``."""
        st = self.stats
        if st is None or st.V is None or self.lam.shape != lam.shape:
            return None
        return extrapolate_values(st, lam - self.lam)

    def __call__(self, lam: Tensor) -> PolicyStats:
        """:func:`policy_stats` of ``lam (R, d)``, warm-started; remembered for the next call."""
        stats = policy_stats(self.mdp, lam @ self.mdp.features_masked.T, init=self.guess(lam), prev=self.stats)
        self.lam, self.stats = lam.clone(), stats
        return stats

    def state_dict(self) -> dict:
        if self.stats is None or self.stats.V is None:
            return {}
        return {"warm_lam": self.lam.clone(), "warm_V": self.stats.V.clone()}

    def load_state_dict(self, state: dict) -> None:
        if "warm_V" not in state:
            self.lam = self.stats = None
            return
        dt = self.mdp.dtype
        self.lam = state["warm_lam"].to(dt)
        self.stats = policy_stats(self.mdp, self.lam @ self.mdp.features_masked.T, init=state["warm_V"].to(dt))


def batch_mce_irl(
    mdp: TabularMDP,
    mu_demo: Tensor,
    starts: Tensor,
    *,
    weights: Tensor | None = None,
    lam0: Tensor | None = None,
    lr: float = 0.5,
    iters: int | None = None,
    radius: float = float("inf"),
    tol: float = 0.0,
    method: str = "gradient",
    horizon: int | None = None,
) -> Tensor:
    """Batch MCE-IRL: the linear reward whose soft-optimal policy has the demonstrations' feature counts.

    Maximises the (weighted) causal log-likelihood ``sum_k w_k (<lambda, mu_demo_k> - V_soft(s_k))``,
    whose gradient is ``sum_k w_k (mu_demo_k - mu^{pi_lambda, s_k})``. ``method`` (one of
    :data:`BATCH_METHODS`) picks the optimiser: ``"gradient"`` (default: ``iters`` projected
    gradient steps of size ``lr``, stopping early once every run's gradient norm is below ``tol``),
    ``"newton"`` (:func:`batch_mce_irl_newton`), ``"lbfgs"`` (:func:`batch_mce_irl_lbfgs`) or
    ``"damped"`` (:func:`batch_mce_irl_damped`), the last three to convergence (``iters`` their
    iteration budget, ``tol`` their tolerance when positive) and then projected onto Omega.

    ``horizon=H`` fits the finite-horizon model instead: the ``H``-step soft value ``V_0`` and the
    ``H``-step feature expectations of the time-indexed soft-optimal policy (demonstrations of at
    most ``H`` steps; any ``gamma`` in ``[0, 1]``), with every optimiser.

    Args:
        mu_demo: ``(K, d)`` or ``(R, K, d)`` demonstrations' (mean) feature counts per start.
        starts: ``(K,)`` start state of each row of ``mu_demo``.
        weights: ``(K,)`` weights summing to 1 (default uniform).
        lam0: ``(d,)`` or ``(R, d)`` initial parameters (default 0).
        lr: step size; iters: number of steps (``None``: the method's own default, 500 for
            ``"gradient"``); radius: Omega's radius.
        tol: stop early once every run's gradient norm is below ``tol``.
        method: the optimiser, one of :data:`BATCH_METHODS`.
        horizon: ``None`` (infinite horizon) or the number of steps ``H``.

    Returns:
        ``(d,)`` or ``(R, d)`` fitted parameters.

    Raises:
        FitDiverged: (a ``ValueError``) when the parameters' norm passes ``1e6`` or stops being
            finite, naming the iteration (the gradient method; the others stop at their optimum).
    """
    if method not in BATCH_METHODS:
        raise ValueError(f"method: unknown {method!r}; expected one of {BATCH_METHODS}")
    if method != "gradient":
        kw = {"weights": weights, "lam0": lam0, "horizon": horizon, **({} if iters is None else {"max_iter": iters})}
        if tol > 0:
            kw["tol"] = tol
        fit = {"newton": batch_mce_irl_newton, "lbfgs": batch_mce_irl_lbfgs, "damped": batch_mce_irl_damped}[method]
        if method in ("lbfgs", "damped") and (mu_demo.dim() == 3 or (lam0 is not None and lam0.dim() == 2)):
            R = max(mu_demo.shape[0] if mu_demo.dim() == 3 else 1, lam0.shape[0] if lam0 is not None and lam0.dim() == 2 else 1)
            mus = mu_demo.expand(R, *mu_demo.shape[-2:]) if mu_demo.dim() == 3 else mu_demo.expand(R, *mu_demo.shape)
            lams = [None] * R if lam0 is None else list(lam0.expand(R, mu_demo.shape[-1]))
            return project_ball(torch.stack([fit(mdp, m, starts, **{**kw, "lam0": l}) for m, l in zip(mus, lams)]), radius)
        return project_ball(fit(mdp, mu_demo, starts, **kw), radius)
    starts = torch.as_tensor(starts, device=mdp.device).long()
    K, d = starts.shape[0], mdp.num_features
    if mu_demo.shape[-2:] != (K, d):
        raise ValueError(f"mu_demo: expected (..., K, d) = (..., {K}, {d}), got {tuple(mu_demo.shape)}")
    w = torch.full((K,), 1.0 / K, dtype=mdp.dtype, device=mdp.device) if weights is None else weights
    lam = torch.zeros(mu_demo.shape[:-2] + (d,), dtype=mdp.dtype, device=mdp.device) if lam0 is None else lam0.clone()
    target = (w[:, None] * mu_demo).sum(-2)
    solve = LinearWarmStart(mdp) if horizon is None else None  # each step's soft VI starts from the previous one's

    def gradient(lam: Tensor) -> tuple[Tensor, None]:
        mu = solve(lam).mu if solve is not None else _horizon_mu(mdp, lam, horizon)[1]
        return target - (w[:, None] * mu[..., starts, :]).sum(-2), None

    lam, _ = projected_ascent(lam, gradient, lr=lr, iters=500 if iters is None else iters, radius=radius, tol=tol,
                              check="batch_mce_irl")
    return lam


def projected_ascent(lam: Tensor, gradient: Callable[[Tensor], tuple[Tensor, Tensor | None]], *, lr: float,
                     iters: int, radius: float, tol: float = 0.0, scale: Tensor | None = None,
                     check: str | None = None) -> tuple[Tensor, Tensor | None]:
    """Projected gradient ascent on a causal log-likelihood, batched over runs: the loop of
    :func:`batch_mce_irl`'s ``"gradient"`` method and of the limited-feedback teacher's estimate
    (:meth:`~torch_aitl.teachers.LimitedFeedbackTeacher.fit`).

    Each of ``iters`` steps is ``lam <- Proj_Omega[lam + lr * scale * g]`` with
    ``(g, like) = gradient(lam)``: ``g (R, d)`` the gradient and ``like (R,)`` the likelihood, or
    ``None``. With a per-run ``scale (R,)`` and a likelihood, a step that lowered a run's likelihood
    by more than ``1e-9`` relative is taken back and that run's ``scale`` halved for good (a guard
    against a step too long for the curvature); without, it is plain gradient ascent. Stops early
    once every run's ``||g|| < tol`` (``tol > 0``); ``check``: the fit's name, to raise
    :class:`FitDiverged` when the parameters diverge.

    Returns:
        ``(lam, scale)``.
    """
    kept = None  # with a guard: (lam, gradient, likelihood) of the last point kept
    for it in range(iters):
        if check is not None:
            _check_params(lam, it, check)
        grad, like = gradient(lam)
        if scale is not None and like is not None:
            if kept is not None:
                worse = like < kept[2] - 1e-9 * (1 + kept[2].abs())
                if bool(worse.any()):
                    scale = torch.where(worse, 0.5 * scale, scale)
                    lam = torch.where(worse[:, None], kept[0], lam)
                    grad = torch.where(worse[:, None], kept[1], grad)
                    like = torch.where(worse, kept[2], like)
            kept = (lam, grad, like)
        lam = project_ball(lam + (lr * grad if scale is None else (lr * scale)[:, None] * grad), radius)
        if tol > 0 and bool((grad.norm(dim=-1) < tol).all()):
            break
    if check is not None:
        _check_params(lam, iters, check)
    return lam, scale


class Learner(ABC):
    """Sequential MCE-IRL for ``R`` runs at once: what teachers and the experiment loop see.

    Attributes:
        mdp: the MDP (the learner knows ``M \\ R``).
        stats: :class:`PolicyStats` of the current policy, every run.
        t: the step the next update is (1 before any demonstration).
        eval_reward: ``(S,)`` or ``(S, A)`` reward under which ``stats.value`` is reported, or ``None``.
        solver, reuse: how :meth:`refresh` solves (:func:`policy_stats`'s ``method`` and ``reuse``;
            defaults ``"auto"``, ``True``): every solver stays selectable, kept factorisations
            included (``reuse="always"``).
        needs_occupancy: whether :meth:`step` needs the demonstrations' state occupancies
            ``rho_xi`` (a reward that is not linear in the features), not only ``mu_xi``.

    Every step is :meth:`update` (the parameters) then :meth:`refresh` (the policy and its
    statistics); the batched loop refreshes the learners that share an MDP together
    (:func:`refresh_together`).
    """

    needs_occupancy = False
    #: ``None``: the infinite-horizon model; ``H``: the ``H``-step one (:class:`FiniteHorizonMCEIRL`).
    horizon: int | None = None

    def __init__(self, mdp: TabularMDP, *, eta: float, schedule: str, radius: float, eval_reward: Tensor | None,
                 eta_key: str, solver: str = "auto", reuse: bool | str = True, warmup_steps: int = 0,
                 warmup_eta: float = 0.5) -> None:
        check_rate(eta, schedule, key=eta_key)
        if schedule == "warmup":
            check_rate(warmup_eta, "constant", key="learner.warmup_eta")
            if not (isinstance(warmup_steps, int) and warmup_steps >= 0):
                raise ValueError(f"learner.warmup_steps: expected an integer >= 0, got {warmup_steps!r}")
        self.mdp, self.eta, self.schedule, self.radius = mdp, float(eta), schedule, float(radius)
        self.warmup_steps, self.warmup_eta = int(warmup_steps), float(warmup_eta)
        self.eval_reward = eval_reward
        self.t = 1
        choose_method(mdp, solver)  # validates the name
        if reuse not in (True, False, "always"):
            raise ValueError(f"reuse: expected True, False or 'always', got {reuse!r}")
        self.solver, self.reuse = solver, reuse

    @property
    @abstractmethod
    def params(self) -> Tensor:
        """``(R, P)``: the parameters the teacher sees (``lambda_t`` or ``theta_t``)."""

    @abstractmethod
    def reward(self, params: Tensor | None = None) -> Tensor:
        """``(R, S)`` rewards of ``params`` (default the current ones)."""

    @abstractmethod
    def gradient(self, starts: Tensor, mu_xi: Tensor | None = None, *, rho_xi: Tensor | None = None) -> Tensor:
        """``(R, P)``: minus the causal log-likelihood's gradient for each run's demonstration."""

    @abstractmethod
    def update(self, starts: Tensor, mu_xi: Tensor | None = None, *, rho_xi: Tensor | None = None) -> None:
        """:meth:`step`'s parameter update alone; :attr:`stats` stay stale until :meth:`refresh`."""

    @abstractmethod
    def averaged_params(self) -> Tensor:
        """``mean_t params_{t+1}`` (the first parameters before any step)."""

    @abstractmethod
    def averaged_reward(self) -> Tensor:
        """``(R, S)``: Algorithm 3's averaged output, as a reward."""

    @abstractmethod
    def state_dict(self) -> dict:
        """Tensors and ints only (checkpoints load with ``weights_only=True``)."""

    @abstractmethod
    def load_state_dict(self, state: dict) -> None:
        ...

    def eta_t(self) -> float:
        return learning_rate(self.schedule, self.eta, self.t, warmup_steps=self.warmup_steps, warmup_eta=self.warmup_eta)

    def step(self, starts: Tensor, mu_xi: Tensor | None = None, *, rho_xi: Tensor | None = None) -> None:
        """One update of every run. Args: ``starts (R,)`` state indices, ``mu_xi (R, d)`` the
        demonstrations' feature counts, ``rho_xi (R, S)`` their occupancies (if :attr:`needs_occupancy`)."""
        self.update(starts, mu_xi, rho_xi=rho_xi)
        self.refresh()

    def refresh(self, init: Tensor | None = None) -> None:
        """Recompute :attr:`stats` for the current parameters, soft VI warm-started from ``init``
        (default :meth:`warm_start`) and reusing what the last refresh kept (its factorisations and
        ``mu``, :func:`policy_stats`'s ``prev``)."""
        self.set_stats(policy_stats(self.mdp, self.reward(), self.eval_reward,
                                    init=self.warm_start() if init is None else init,
                                    prev=getattr(self, "stats", None), method=self.solver, reuse=self.reuse))

    def set_stats(self, stats: PolicyStats) -> None:
        """Take ``stats`` as those of the current parameters (remembered for :meth:`warm_start`)."""
        self.stats = stats
        self._stats_params = self.params.clone()

    def warm_start(self) -> Tensor | None:
        """``(R, S)``: a guess of the soft values for the current parameters, from the current
        :attr:`stats` (the solution for the parameters they were computed at, :meth:`set_stats`), or
        ``None`` (none yet, or an MDP of bounded depth, where soft VI needs none).

        By default :attr:`stats`' own ``V``; a learner may extrapolate (:class:`SequentialMCEIRL`).
        ``V`` travels in :meth:`state_dict` (``"V"``) and :meth:`load_state_dict` re-solves from it:
        the saved values solve the saved parameters to tolerance, so they come back unchanged, and
        with them the policy, ``mu`` and the kept factorisations (those of that policy: each refresh
        ends by factorising its final policy, :func:`policy_stats`), so a resumed run continues from
        the very numbers an uninterrupted one has.
        """
        stats = getattr(self, "stats", None)
        if stats is None or stats.V is None:
            return None
        return self._extrapolate(stats, self.params - self._stats_params)

    def _extrapolate(self, stats: PolicyStats, step: Tensor) -> Tensor:
        """The warm start after the parameters moved by ``step (R, P)`` since ``stats``: ``stats.V``."""
        return stats.V

    def _warm_state(self) -> dict:
        V = self.warm_start()
        return {} if V is None else {"V": V.clone()}

    def _load_warm(self, state: dict) -> None:
        V = state.get("V")
        self.refresh(init=None if V is None else V.to(self.mdp.dtype))

    def output_policy(self, averaged: bool) -> Tensor:
        """``(R, S, A)``: the soft-optimal policy of the averaged reward (Algorithm 3) if ``averaged``,
        else ``pi_{T+1}`` (Algorithm 4)."""
        if not averaged:
            return self.stats.policy
        return soft_value_iteration(self.mdp, self.averaged_reward()).policy.detach()

    def refreshes_with(self, other: "Learner") -> bool:
        """Whether one :func:`policy_stats` call can refresh both (same horizon, MDP and evaluation
        reward, by value, and the same solver options)."""
        return (self.horizon == other.horizon and _same_mdp(self.mdp, other.mdp)
                and _same_reward(self.eval_reward, other.eval_reward)
                and (self.solver, self.reuse) == (other.solver, other.reuse))


class SequentialMCEIRL(Learner):
    """Algorithm 2 for ``R`` runs at once: online projected gradient on ``lambda (R, d)``.

    Args:
        mdp: the MDP.
        lam1: ``(R, d)`` initial parameters ``lambda_1``.
        eta: learning rate (or the schedule's scale); schedule: one of :data:`SCHEDULES`.
        warmup_steps, warmup_eta: ``schedule="warmup"``: ``warmup_eta / sqrt(t)`` for ``t <= warmup_steps``,
            then the constant ``eta``.
        radius: Omega's radius ``r``.
        eval_reward: ``(S,)`` or ``(S, A)``, optional: the reward under which to report the policy's value.
        solver, reuse: how the policy statistics are solved (:class:`Learner`).
    """

    def __init__(self, mdp: TabularMDP, lam1: Tensor, *, eta: float, schedule: str = "constant",
                 radius: float = float("inf"), eval_reward: Tensor | None = None, solver: str = "auto",
                 reuse: bool | str = True, warmup_steps: int = 0, warmup_eta: float = 0.5) -> None:
        super().__init__(mdp, eta=eta, schedule=schedule, radius=radius, eval_reward=eval_reward, eta_key="learner.eta",
                         solver=solver, reuse=reuse, warmup_steps=warmup_steps, warmup_eta=warmup_eta)
        self.lam = project_ball(lam1.to(mdp.dtype), self.radius)
        self.lam_sum = torch.zeros_like(self.lam)
        self.refresh()

    @property
    def params(self) -> Tensor:
        return self.lam

    def reward(self, lam: Tensor | None = None) -> Tensor:
        return (self.lam if lam is None else lam) @ self.mdp.features_masked.T

    def _extrapolate(self, stats: PolicyStats, step: Tensor) -> Tensor:
        return extrapolate_values(stats, step)

    def gradient(self, starts: Tensor, mu_xi: Tensor | None = None, *, rho_xi: Tensor | None = None) -> Tensor:
        """``(R, d)``: ``mu^{pi_t, s_{t,0}} - mu^{xi_t}`` (``rho_xi`` is not needed)."""
        if mu_xi is None:
            raise ValueError("linear learner: needs the demonstrations' feature counts mu_xi (R, d)")
        rows = torch.arange(self.lam.shape[0], device=self.lam.device)
        return self.stats.mu[rows, starts] - mu_xi

    def update(self, starts: Tensor, mu_xi: Tensor | None = None, *, rho_xi: Tensor | None = None) -> None:
        self.lam = project_ball(self.lam - self.eta_t() * self.gradient(starts, mu_xi), self.radius)
        self.lam_sum = self.lam_sum + self.lam
        self.t += 1

    def averaged_params(self) -> Tensor:
        """``lambda_avg = mean_t lambda_{t+1}`` (Algorithm 3's output; ``lambda_1`` before any step)."""
        return self.lam_sum / (self.t - 1) if self.t > 1 else self.lam.clone()

    def averaged_reward(self) -> Tensor:
        return self.reward(self.averaged_params())

    def state_dict(self) -> dict:
        return {"lam": self.lam.clone(), "lam_sum": self.lam_sum.clone(), "t": self.t, **self._warm_state()}

    def load_state_dict(self, state: dict) -> None:
        self.lam = state["lam"].to(self.mdp.dtype)
        self.lam_sum = state["lam_sum"].to(self.mdp.dtype)
        self.t = int(state["t"])
        self._load_warm(state)


def finite_horizon_stats(mdp: TabularMDP, reward: Tensor, eval_reward: Tensor | None = None, *,
                         horizon: int) -> PolicyStats:
    """:class:`PolicyStats` of the ``horizon``-step model of rewards ``reward (R, S)``.

    ``policy (R, H, S, A)``: the time-indexed soft-optimal policy (soft VI over ``H`` steps);
    ``mu (R, S, d)``: its ``H``-step feature expectations from every state at step 0,
    ``sum_{t<H} gamma^t E[phi(s_t) | s_0 = s]``; ``value (R, S)``: its ``H``-step value under
    ``eval_reward`` (``(S,)`` or ``(S, A)``); ``V`` ``None`` (the backward recursion is exact and
    needs no warm start). Constants (no autograd graph). Any ``gamma`` in ``[0, 1]``.
    """
    policy = soft_value_iteration(mdp, reward.detach(), horizon=horizon).policy.detach()
    mu = feature_expectations(mdp, policy, horizon=horizon)
    value = None
    if eval_reward is not None:
        value = policy_value(mdp, policy, eval_reward.detach(), state_action=eval_reward.dim() == 2, horizon=horizon)
    return PolicyStats(policy, mu, value, None)


class FiniteHorizonMCEIRL(SequentialMCEIRL):
    """Algorithm 2 on the ``H``-step model: :class:`SequentialMCEIRL`'s update, its policy the
    time-indexed soft-optimal one over ``horizon`` steps and ``mu^{pi_t, s}`` its ``H``-step
    feature expectations (:func:`finite_horizon_stats`), so the gradient ``mu^{pi_t, s} - mu^xi``
    is that of the ``H``-step causal log-likelihood of demonstrations of at most ``H`` steps.

    ``stats.policy`` is ``(R, H, S, A)``. Each learner refreshes alone (:meth:`refreshes_with` is
    False: :func:`refresh_together`'s batched solve is the infinite-horizon one).

    Args: as :class:`SequentialMCEIRL`, and ``horizon`` the number of steps ``H``.
    """

    def __init__(self, mdp: TabularMDP, lam1: Tensor, *, horizon: int, eta: float, schedule: str = "constant",
                 radius: float = float("inf"), eval_reward: Tensor | None = None, warmup_steps: int = 0,
                 warmup_eta: float = 0.5) -> None:
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon: expected a positive number of steps, got {horizon!r}")
        self.horizon = int(horizon)
        super().__init__(mdp, lam1, eta=eta, schedule=schedule, radius=radius, eval_reward=eval_reward,
                         warmup_steps=warmup_steps, warmup_eta=warmup_eta)

    def refresh(self, init: Tensor | None = None) -> None:
        self.set_stats(finite_horizon_stats(self.mdp, self.reward(), self.eval_reward, horizon=self.horizon))

    def refreshes_with(self, other: "Learner") -> bool:
        return False

    def output_policy(self, averaged: bool) -> Tensor:
        """``(R, H, S, A)``: the time-indexed policy of the averaged reward if ``averaged``, else ``pi_{T+1}``."""
        if not averaged:
            return self.stats.policy
        return soft_value_iteration(self.mdp, self.averaged_reward(), horizon=self.horizon).policy.detach()


def adam_step(theta: Tensor, g: Tensor, m: Tensor, v: Tensor, k: int, lr: float, *,
              betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> tuple[Tensor, Tensor, Tensor]:
    """One Adam step (``torch.optim.Adam``'s arithmetic) on a batch of parameters; returns ``(theta, m, v)``.

    Functional, so that ``R`` runs' states are plain ``(R, P)`` tensors that checkpoint as such.
    ``k >= 1`` is the step number (bias correction).
    """
    b1, b2 = betas
    m = torch.lerp(m, g, 1 - b1)
    v = v * b2 + g * g * (1 - b2)
    denom = (v.sqrt() / math.sqrt(1 - b2**k)) + eps
    return theta - (lr / (1 - b1**k)) * (m / denom), m, v


class NeuralMCEIRL(Learner):
    """Sequential MCE-IRL for a reward module, ``R`` runs batched: ``theta (R, P)``.

    Each step ``theta <- theta - eta_t J^T (rho^{pi_t, s_{t,0}} - rho^{xi_t})`` (``optimizer="sgd"``,
    Algorithm 2 with ``mu`` replaced by ``rho`` and an optional ball projection), or Adam on the
    same gradient (``optimizer="adam"``; the teacher's objective (6) then no longer describes
    the learner's step exactly).

    Args:
        mdp: the MDP.
        reward_fn: the reward module as a :class:`~torch_aitl.rewards.FunctionalReward`.
        theta1: ``(R, P)`` initial parameters.
        eta: learning rate (or the schedule's scale); schedule: one of :data:`SCHEDULES`.
        optimizer: ``"sgd"`` or ``"adam"``; betas, eps: Adam's constants.
        radius: project ``theta`` onto the ball of this radius after each step (``inf``: none).
        eval_reward: ``(S,)`` or ``(S, A)`` reward under which to report the policy's value.
        solver, reuse: how the policy statistics are solved (:class:`Learner`).
    """

    needs_occupancy = True

    def __init__(self, mdp: TabularMDP, reward_fn, theta1: Tensor, *, eta: float, schedule: str = "constant",
                 optimizer: str = "sgd", betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 radius: float = float("inf"), eval_reward: Tensor | None = None, solver: str = "auto",
                 reuse: bool | str = True, warmup_steps: int = 0, warmup_eta: float = 0.5) -> None:
        super().__init__(mdp, eta=eta, schedule=schedule, radius=radius, eval_reward=eval_reward, eta_key="reward.eta",
                         solver=solver, reuse=reuse, warmup_steps=warmup_steps, warmup_eta=warmup_eta)
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"reward.optimizer: unknown {optimizer!r}; expected one of {OPTIMIZERS}")
        if theta1.dim() != 2 or theta1.shape[1] != reward_fn.num_params:
            raise ValueError(f"theta1: expected (R, P) with P = {reward_fn.num_params}, got {tuple(theta1.shape)}")
        self.reward_fn, self.optimizer = reward_fn, optimizer
        self.betas, self.eps = (float(betas[0]), float(betas[1])), float(eps)
        self._set(project_ball(theta1.to(mdp.dtype).detach().clone(), self.radius))
        self.theta_sum = torch.zeros_like(self.theta)
        self.m = torch.zeros_like(self.theta)
        self.v = torch.zeros_like(self.theta)
        self.refresh()
        self.reward_sum = torch.zeros_like(self.current_reward)

    def _set(self, theta: Tensor) -> None:
        self.theta = theta
        self.current_reward = self.reward_fn(theta).detach()

    @property
    def params(self) -> Tensor:
        return self.theta

    def reward(self, theta: Tensor | None = None) -> Tensor:
        return self.current_reward if theta is None else self.reward_fn(theta).detach()

    def occupancy(self, starts: Tensor) -> Tensor:
        """``(R, S)``: ``rho^{pi_t, s_r}`` of each run's start state ``starts (R,)``."""
        onehot = torch.nn.functional.one_hot(starts, self.mdp.num_states).to(self.mdp.dtype)
        return occupancy_from(self.mdp, self.stats.policy, onehot)

    def gradient(self, starts: Tensor, mu_xi: Tensor | None = None, *, rho_xi: Tensor | None = None) -> Tensor:
        """``(R, P)``: ``J^T (rho^{pi_t, s_{t,0}} - rho^{xi_t})``, one VJP for all runs (``mu_xi`` is
        not used: a nonlinear reward needs the demonstration's state occupancy, not only its features)."""
        if rho_xi is None:
            raise ValueError("neural learner: needs the demonstrations' occupancies rho_xi (R, S)")
        return self.reward_fn.vjp(self.theta, self.occupancy(starts) - rho_xi)

    def update(self, starts: Tensor, mu_xi: Tensor | None = None, *, rho_xi: Tensor | None = None) -> None:
        g = self.gradient(starts, mu_xi, rho_xi=rho_xi)
        eta = self.eta_t()
        if self.optimizer == "sgd":
            theta = self.theta - eta * g
        else:
            theta, self.m, self.v = adam_step(self.theta, g, self.m, self.v, self.t, eta, betas=self.betas, eps=self.eps)
        self._set(project_ball(theta, self.radius))
        self.theta_sum = self.theta_sum + self.theta
        self.reward_sum = self.reward_sum + self.current_reward
        self.t += 1

    def averaged_params(self) -> Tensor:
        return self.theta_sum / (self.t - 1) if self.t > 1 else self.theta.clone()

    def averaged_reward(self) -> Tensor:
        """``(R, S)``: ``mean_t R_{theta_{t+1}}``, Algorithm 3's average taken in reward space (for a
        linear reward the reward of ``lambda_avg``; averaging a network's weights is not meaningful)."""
        return self.reward_sum / (self.t - 1) if self.t > 1 else self.current_reward.clone()

    def state_dict(self) -> dict:
        return {"theta": self.theta.clone(), "theta_sum": self.theta_sum.clone(), "reward_sum": self.reward_sum.clone(),
                "m": self.m.clone(), "v": self.v.clone(), "t": self.t, **self._warm_state()}

    def load_state_dict(self, state: dict) -> None:
        dt = self.mdp.dtype
        self._set(state["theta"].to(dt))
        self.theta_sum, self.reward_sum = state["theta_sum"].to(dt), state["reward_sum"].to(dt)
        self.m, self.v = state["m"].to(dt), state["v"].to(dt)
        self.t = int(state["t"])
        self._load_warm(state)


def _same_mdp(a: TabularMDP, b: TabularMDP) -> bool:
    if a is b:
        return True
    if a.gamma != b.gamma or a.is_sparse != b.is_sparse or a.features.shape != b.features.shape:
        return False
    arrays = ("features", "terminal") + (("next_states", "next_probs") if a.is_sparse else ("transitions",))
    return all(getattr(a, k).shape == getattr(b, k).shape and torch.equal(getattr(a, k), getattr(b, k)) for k in arrays)


def _same_reward(a: Tensor | None, b: Tensor | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and a.shape == b.shape and torch.equal(a, b))


def batch_groups(learners) -> list[list[int]]:
    """Indices of learners that :func:`refresh_together` can batch: one group per (MDP, evaluation
    reward), compared by value (:meth:`Learner.refreshes_with`)."""
    groups: list[list[int]] = []
    for i, learner in enumerate(learners):
        for g in groups:
            if learners[g[0]].refreshes_with(learner):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def refresh_together(learners, groups: list[list[int]] | None = None) -> list[PolicyStats]:
    """:meth:`Learner.refresh` for several learners, one :func:`policy_stats` per group.

    The runs of a group (see :func:`batch_groups`) are concatenated into one ``(sum R, S)``
    batch, so the soft VI and the feature-expectation solve pay their per-operation cost once,
    not once per learner. The same numbers as refreshing each learner alone. Returns each
    group's concatenated :class:`PolicyStats` (the learners hold row slices of it).
    """
    out = []
    for g in batch_groups(learners) if groups is None else groups:
        if len(g) == 1:
            learners[g[0]].refresh()
            out.append(learners[g[0]].stats)
            continue
        first = learners[g[0]]
        rewards = torch.cat([learners[i].reward() for i in g])
        warm = [learners[i].warm_start() for i in g]
        init = None if any(v is None for v in warm) else torch.cat(warm)
        stats = policy_stats(first.mdp, rewards, first.eval_reward, init=init,
                             prev=_cat_stats([getattr(learners[i], "stats", None) for i in g]),
                             method=first.solver, reuse=first.reuse)
        lo = 0
        for i in g:
            hi = lo + learners[i].params.shape[0]
            learners[i].set_stats(stats.rows(lo, hi))
            lo = hi
        out.append(stats)
    return out


def _cat_stats(parts: list[PolicyStats | None]) -> PolicyStats | None:
    """Several learners' statistics as one batch (for :func:`policy_stats`'s ``prev``), or ``None``
    when one of them has none to reuse."""
    if any(p is None or p.V is None or p.factors is None for p in parts):
        return None
    value = None if any(p.value is None for p in parts) else torch.cat([p.value for p in parts])
    return PolicyStats(torch.cat([p.policy for p in parts]), torch.cat([p.mu for p in parts]), value,
                       torch.cat([p.V for p in parts]), KeptFactors.cat([p.factors for p in parts]))


def mce_log_likelihood(mdp: TabularMDP, lam: Tensor, mu_demo: Tensor, starts: Tensor, weights: Tensor, *,
                       warm: dict | None = None, horizon: int | None = None) -> Tensor:
    """Expected causal log-likelihood ``sum_k w_k (<lambda, mu_demo_k> - V_soft_lambda(s_k))`` (eq. 1).

    Exact for demonstrations' mean feature counts ``mu_demo (K, d)`` from starts ``(K,)``: along a
    trajectory ``log pi(a|s) = Q(s, a) - V(s)`` and ``Q(s, a) = R(s) + gamma V(s')`` for deterministic
    transitions, so the sum telescopes to the discounted reward minus the start state's soft
    value; in expectation for stochastic transitions.

    ``warm``: a dict that an optimiser's evaluations share: soft VI starts from the values of the
    previous evaluation (``warm["V"]``, updated here), the same fixed point to tolerance.
    ``horizon=H``: the ``H``-step model (``V_0`` of the time-indexed soft VI; ``warm`` unused).
    """
    if horizon is not None:
        V0 = soft_value_iteration(mdp, lam @ mdp.features_masked.T, horizon=horizon).V[..., 0, :]
        return (weights * ((mu_demo * lam).sum(-1) - V0[starts])).sum()
    init = None if warm is None else warm.get("V")
    V = soft_value_iteration(mdp, lam @ mdp.features_masked.T, init=init).V
    if warm is not None and mdp.depth is None:
        warm["V"] = V.detach()
    return (weights * ((mu_demo * lam).sum(-1) - V[starts])).sum()


#: The one L-BFGS set-up of batch MCE-IRL (:func:`maximise`).
LBFGS_OPTIONS = {"history_size": 20, "line_search_fn": "strong_wolfe"}
_LINE_SEARCH_TRIALS = 25  # torch.optim.LBFGS's strong-Wolfe line search's own default (max_ls)
#: Why :func:`maximise` stopped (:attr:`Maximised.stopped`, :attr:`torch_aitl.fit.FitResult.stopped`).
STOPS = ("converged", "diverged", "max_iter", "line_search", "callback")


@dataclass
class Maximised:
    """What :func:`maximise` returns."""

    params: Tensor  #: ``theta0``'s shape: the last iterate (detached)
    history: list  #: one row per iterate (line-search trials have none): ``{"iteration": k, **row}``
    converged: bool  #: every run's gradient norm reached ``tol``
    iterations: int  #: optimiser steps taken
    stopped: str  #: one of :data:`STOPS`
    why: str | None  #: unconverged (except ``"diverged"``): why, in words


def maximise(evaluate: Callable[[Tensor], tuple[Tensor, Tensor, dict]], theta0: Tensor, *, optimizer: str,
             lr: float = 1.0, tol: float = 1e-9, max_iter: int = 500,
             callback: Callable[[dict], object] | None = None) -> Maximised:
    """The one optimisation loop of batch MCE-IRL for a parametrised reward: minimises
    ``evaluate``'s loss (minus the causal log-likelihood, summed over runs) with one of
    :data:`FIT_OPTIMIZERS`, one iteration at a time.

    * ``"lbfgs"``: ``torch.optim.LBFGS`` (:data:`LBFGS_OPTIONS`, step ``lr``) stepped one iteration
      per call, its curvature memory kept between calls: the iterates of one long call, with a
      row per iteration. Its line search couples whatever it is given: one run, ``theta0 (P,)``.
    * ``"adam"``, ``"sgd"``: ``torch.optim`` steps of size ``lr`` on ``theta0 (P,)`` or ``(R, P)``
      (element-wise, so ``R`` runs step as ``R`` separate fits would).

    Stops once every run's gradient 2-norm is at most ``tol`` (``"converged"``), after
    ``max_iter`` steps, when a run's parameters' norm passes :data:`DIVERGED_NORM` (``"diverged"``:
    the optimum lies at infinity), when L-BFGS's line search finds no better point twice running
    (``"line_search"``: round-off near the optimum; its memory is restarted once in between), or
    when ``callback(row)`` returns ``True``. Each point is evaluated once (the optimiser's
    re-evaluation of the current point is served from the last one).

    Args:
        evaluate: ``theta -> (loss (), grad (theta's shape), row)``: the loss, its gradient, and
            the numbers of the history row at ``theta``.
        theta0: ``(P,)`` or ``(R, P)`` initial parameters.
    """
    if optimizer not in FIT_OPTIMIZERS:
        raise ValueError(f"optimizer: unknown {optimizer!r}; expected one of {FIT_OPTIMIZERS}")
    if optimizer == "lbfgs" and theta0.dim() > 1 and theta0.shape[0] > 1:
        raise ValueError(f"maximise: L-BFGS fits one run at a time; got theta0 of shape {tuple(theta0.shape)}")
    theta = theta0.detach().clone().requires_grad_()
    cache: dict = {}

    def at_theta() -> Tensor:
        x = theta.detach()
        if "theta" not in cache or not torch.equal(cache["theta"], x):
            loss, grad, row = evaluate(x.clone())
            cache.update(theta=x.clone(), loss=loss.detach(), grad=grad.detach(), row=row)
        theta.grad = cache["grad"].clone()
        return cache["loss"]

    if optimizer == "lbfgs":
        # One iteration per step(), so that every iteration gets a row and this loop's own tests
        # decide convergence and divergence (LBFGS's own tolerances are off). max_eval bounds the
        # line search too (to max_eval minus the step's first evaluation): its default for one
        # iteration, 1, would leave the line search a single trial step, so allow it the 25 trials
        # it has by default.
        opt = torch.optim.LBFGS([theta], lr=lr, max_iter=1, max_eval=1 + _LINE_SEARCH_TRIALS, tolerance_grad=0.0,
                                tolerance_change=0.0, **LBFGS_OPTIONS)
    else:
        opt = (torch.optim.Adam if optimizer == "adam" else torch.optim.SGD)([theta], lr=lr)
    history: list = []
    iterations, restarted, converged = 0, False, False
    why, stopped = f"the budget max_iter={int(max_iter)} ran out", "max_iter"
    for it in range(int(max_iter) + 1):
        at_theta()
        row = {"iteration": it, **cache["row"]}
        history.append(row)
        stop = callback(row) if callback is not None else None
        if bool((cache["grad"].norm(dim=-1) <= tol).all()):
            converged, stopped, why = True, "converged", None
            break
        if stop is True or it == max_iter:
            if it != max_iter:
                why, stopped = "the callback stopped it", "callback"
            break
        before = theta.detach().clone()
        opt.step(at_theta) if optimizer == "lbfgs" else opt.step()  # Adam, SGD: theta.grad is this point's
        iterations += 1
        if float(theta.detach().norm(dim=-1).max()) > DIVERGED_NORM:
            why, stopped = None, "diverged"
            break
        if torch.equal(before, theta.detach()):
            if restarted or optimizer != "lbfgs":
                why = "the line search found no better point (round-off near the optimum, or a flat objective)"
                stopped = "line_search"
                break
            restarted = True
            opt.state.clear()
        else:
            restarted = False
    return Maximised(theta.detach(), history, converged, iterations, stopped, why)


def autograd_loss(loss: Callable[[Tensor], Tensor]) -> Callable[[Tensor], tuple[Tensor, Tensor, dict]]:
    """A :func:`maximise` ``evaluate`` from a differentiable ``loss(theta)``: its gradient by autograd, no row."""

    def evaluate(theta: Tensor) -> tuple[Tensor, Tensor, dict]:
        x = theta.requires_grad_()
        value = loss(x)
        (grad,) = torch.autograd.grad(value, x)
        return value.detach(), grad, {}

    return evaluate


def batch_mce_irl_lbfgs(
    mdp: TabularMDP,
    mu_demo: Tensor,
    starts: Tensor,
    *,
    weights: Tensor | None = None,
    lam0: Tensor | None = None,
    max_iter: int = 500,
    tol: float = 1e-9,
    horizon: int | None = None,
) -> Tensor:
    """Batch MCE-IRL to convergence with L-BFGS (strong-Wolfe line search) on the log-likelihood.

    Much faster than plain gradient ascent on the ill-conditioned car world. The gradient is the
    closed form ``mu_demo - mu^{pi_lambda}`` (autograd through soft VI's implicit backward), so every
    step is a combination of gradients and stays in the identifiable subspace reachable from ``lam0``.

    Args:
        mu_demo: ``(K, d)``; starts ``(K,)``; weights ``(K,)`` (default uniform); lam0 ``(d,)`` (default 0).
        horizon: ``None`` or ``H``, as for :func:`batch_mce_irl`.

    Returns:
        ``(d,)`` the maximiser reachable from ``lam0``.
    """
    starts = torch.as_tensor(starts, device=mdp.device).long()
    K, d = starts.shape[0], mdp.num_features
    if mu_demo.shape != (K, d):
        raise ValueError(f"mu_demo: expected (K, d) = ({K}, {d}), got {tuple(mu_demo.shape)}")
    w = torch.full((K,), 1.0 / K, dtype=mdp.dtype, device=mdp.device) if weights is None else weights
    lam0 = torch.zeros(d, dtype=mdp.dtype, device=mdp.device) if lam0 is None else lam0
    warm: dict = {}  # the line search's evaluations are nearby: each soft VI starts from the last one's values
    _check_params(lam0, 0, "batch_mce_irl_lbfgs")
    lam = maximise(autograd_loss(lambda lam: -mce_log_likelihood(mdp, lam, mu_demo, starts, w, warm=warm,
                                                                horizon=horizon)),
                   lam0, optimizer="lbfgs", max_iter=max_iter, tol=tol).params
    _check_params(lam, max_iter, "batch_mce_irl_lbfgs")
    return lam


def _mce_objective(mdp: TabularMDP, lam: Tensor, target: Tensor, start_w: Tensor, warm: dict | None = None,
                   horizon: int | None = None) -> tuple[Tensor, Tensor]:
    """``f (R,)``: the weighted causal log-likelihood ``<lambda, target> - <start_w, V_soft_lambda>`` of
    ``lam (R, d)``, and the soft-optimal policy ``(R, S, A)`` (``(R, H, S, A)`` with ``horizon=H``,
    ``V_0`` then in ``f``). ``warm``: as :func:`mce_log_likelihood`'s."""
    if horizon is not None:
        with torch.no_grad():
            sv = soft_value_iteration(mdp, lam @ mdp.features_masked.T, horizon=horizon)
        return (lam * target).sum(-1) - (sv.V[..., 0, :] * start_w).sum(-1), sv.policy
    init = None if warm is None else warm.get("V")
    with torch.no_grad():
        sv = soft_value_iteration(mdp, lam @ mdp.features_masked.T, init=init)
    if warm is not None and mdp.depth is None:
        warm["V"] = sv.V
    return (lam * target).sum(-1) - (sv.V * start_w).sum(-1), sv.policy


def _mce_newton_parts_fh(mdp: TabularMDP, lam: Tensor, target: Tensor, start_w: Tensor, horizon: int
                         ) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_mce_newton_parts` of the ``horizon``-step model: ``H = d mu / d lambda`` by autograd
    through the time-indexed backups (``d`` backward passes of the gradient; exact)."""
    x = lam.detach().clone().requires_grad_()
    with torch.enable_grad():
        sv = soft_value_iteration(mdp, x @ mdp.features_masked.T, horizon=horizon, grad="unroll")
        f = (x * target).sum(-1) - (sv.V[..., 0, :] * start_w).sum(-1)
        (g,) = torch.autograd.grad(f.sum(), x, create_graph=True)  # (R, d): target - mu
        rows = [torch.autograd.grad(g[:, i].sum(), x, retain_graph=True)[0] for i in range(g.shape[-1])]
    H = -torch.stack(rows, dim=-2)  # (R, d, d): rows d g_i / d lambda, runs independent
    return f.detach(), g.detach(), 0.5 * (H + H.transpose(-1, -2))


def _mce_newton_parts(mdp: TabularMDP, lam: Tensor, target: Tensor, start_w: Tensor, warm: dict | None = None,
                      horizon: int | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """``f (R,)``, gradient ``g (R, d)`` and Hessian ``-H (R, d, d)`` of the log-likelihood at ``lam (R, d)``.

    ``g = target - mu^{pi, start_w}``. ``H = d mu^{pi, start_w} / d lambda`` in closed form: with
    ``M(s, a) = E[mu(s') | s, a]``, ``d pi(a|s) / d lambda = gamma pi(a|s) (M(s, a) - E_pi M(s, .))``,
    so ``d mu(s)`` gathers ``C(s) = gamma^2 Cov_{a ~ pi(s)}[M(s, a)]`` along the discounted
    occupancy ``rho`` from ``start_w``: ``H = sum_s rho(s) C(s)`` (symmetric PSD; one forward and
    one transposed solve, no autograd). ``horizon=H``: :func:`_mce_newton_parts_fh`.
    """
    if horizon is not None:
        return _mce_newton_parts_fh(mdp, lam, target, start_w, horizon)
    f, policy = _mce_objective(mdp, lam, target, start_w, warm)
    mu = solve_forward(mdp, policy, mdp.features_masked)  # (R, S, d)
    rho = occupancy_from(mdp, policy, start_w)  # (R, S)
    M = mdp.expect_next(mu.transpose(-1, -2))  # (R, d, S, A)
    dev = M - (M * policy.unsqueeze(1)).sum(-1, keepdim=True)
    H = mdp.gamma ** 2 * torch.einsum("rs,rsa,risa,rjsa->rij", rho, policy, dev, dev)
    g = target - (rho.unsqueeze(-1) * mdp.features_masked).sum(-2)  # mu^{pi, start_w} = sum_s rho(s) phi(s)
    return f, g, 0.5 * (H + H.transpose(-1, -2))


def _fit_problem(
    mdp: TabularMDP, mu_demo: Tensor, starts: Tensor, weights: Tensor | None, lam0: Tensor | None,
) -> tuple[Tensor, Tensor, Tensor, bool]:
    """A batch MCE-IRL problem in the form the Newton fits use, its shapes checked.

    Args: ``mu_demo (K, d)`` or ``(R, K, d)``, ``starts (K,)``, ``weights (K,)`` (default
    uniform), ``lam0 (d,)`` or ``(R, d)`` (default 0).
    Returns ``(lam (R, d), target (R, d), start_w (S,), single)``: a copy of the start, the
    weighted demonstrations' feature counts, the start weights per state, and whether the call
    was for one fit (no batch dimension anywhere).
    """
    starts = torch.as_tensor(starts, device=mdp.device).long()
    K, d = starts.shape[0], mdp.num_features
    if mu_demo.shape[-2:] != (K, d) or mu_demo.dim() not in (2, 3):
        raise ValueError(f"mu_demo: expected (K, d) or (R, K, d) with (K, d) = ({K}, {d}), got {tuple(mu_demo.shape)}")
    w = torch.full((K,), 1.0 / K, dtype=mdp.dtype, device=mdp.device) if weights is None else weights
    lam = torch.zeros(d, dtype=mdp.dtype, device=mdp.device) if lam0 is None else lam0.detach()
    single = mu_demo.dim() == 2 and lam.dim() == 1
    R = max(mu_demo.shape[0] if mu_demo.dim() == 3 else 1, lam.shape[0] if lam.dim() == 2 else 1)
    target = (w[:, None] * mu_demo).sum(-2).expand(R, d)  # (R, d)
    start_w = torch.zeros(mdp.num_states, dtype=mdp.dtype, device=mdp.device).index_add_(0, starts, w)
    return lam.expand(R, d).clone(), target, start_w, single


def batch_mce_irl_newton(
    mdp: TabularMDP,
    mu_demo: Tensor,
    starts: Tensor,
    *,
    weights: Tensor | None = None,
    lam0: Tensor | None = None,
    max_iter: int = 100,
    tol: float = 1e-10,
    horizon: int | None = None,
) -> Tensor:
    """Batch MCE-IRL to convergence by Newton's method with a backtracking line search, batched over runs.

    Maximises the causal log-likelihood ``sum_k w_k (<lambda, mu_demo_k> - V_soft_lambda(s_k))`` (eq. 1)
    for every run at once. Its Hessian is minus the Fisher matrix ``d mu^{pi_lambda} / d lambda``
    (:func:`_mce_newton_parts`), singular along the directions of ``lambda`` that change no policy;
    the step ``H^+ g`` (pseudo-inverse, eigenvalues below ``1e-9`` of the largest dropped, ``1e-4``
    in float32) never moves along them, so from ``lam0`` the iterates stay in ``lam0`` plus the
    identifiable subspace, where the optimum is unique: the point L-BFGS from ``lam0`` converges to.
    Each run halves its step until the Armijo condition holds; once the Newton decrement
    ``g^T H^+ g`` is at rounding level the full step is taken (there the quadratic model is exact
    to rounding and the test would only see noise). A few iterations reach ``tol``; no
    ``torch.optim`` (whose import costs a second).

    Args:
        mu_demo: ``(K, d)`` or ``(R, K, d)`` demonstrations' (mean) feature counts per start.
        starts: ``(K,)`` start state of each row of ``mu_demo``.
        weights: ``(K,)`` weights summing to 1 (default uniform).
        lam0: ``(d,)`` or ``(R, d)`` initial parameters (default 0).
        max_iter: Newton iterations at most.
        tol: stop once every run's gradient within the identifiable subspace (``g`` projected onto
            the range of ``H``; all of ``g`` for feature expectations of policies) has
            ``max |g| <= tol``, or its step is at rounding level.
        horizon: ``None`` or ``H``, as for :func:`batch_mce_irl`.

    Returns:
        ``(d,)`` or ``(R, d)`` fitted parameters (the batch shape of ``mu_demo`` / ``lam0``).
    """
    lam, target, start_w, single = _fit_problem(mdp, mu_demo, starts, weights, lam0)
    R = lam.shape[0]
    eps = torch.finfo(mdp.dtype).eps
    rel = 1e-9 if mdp.dtype == torch.float64 else 1e-4
    active = torch.ones(R, dtype=torch.bool, device=mdp.device)
    for _ in range(max_iter):
        f, g, H = _mce_newton_parts(mdp, lam, target, start_w, horizon=horizon)
        evals, evecs = torch.linalg.eigh(H)
        keep = evals > rel * evals.amax(-1, keepdim=True).clamp_min(1e-300)
        coef = evecs.transpose(-1, -2) @ g.unsqueeze(-1)  # (R, d, 1): g in H's eigenbasis
        # Stationary where it can be: demonstrations that no policy matches exactly (other data than
        # feature expectations) leave a gradient along the invisible directions that no step removes.
        active &= (evecs @ (keep.unsqueeze(-1) * coef)).abs().amax((-2, -1)) > tol
        if not bool(active.any()):
            break
        inv = torch.where(keep, 1.0 / evals, 0.0)
        p = (evecs @ (inv.unsqueeze(-1) * coef)).squeeze(-1)  # H^+ g, (R, d)
        dec = (g * p).sum(-1)  # the Newton decrement, >= 0
        near = dec <= 1e3 * eps * f.abs().clamp_min(1.0)
        alpha = torch.ones(R, dtype=mdp.dtype, device=mdp.device)
        ok = near | ~active
        for _ in range(60):
            if bool(ok.all()):
                break
            f_new, _ = _mce_objective(mdp, lam + alpha[:, None] * p, target, start_w, horizon=horizon)
            ok = ok | (f_new >= f + 1e-4 * alpha * dec)
            alpha = torch.where(ok, alpha, 0.5 * alpha)
        moved = active & ok  # a run whose line search found no ascent is done: it cannot improve
        lam = torch.where(moved[:, None], lam + alpha[:, None] * p, lam)
        small = (alpha[:, None] * p).abs().amax(-1) <= 10 * eps * lam.abs().amax(-1).clamp_min(1.0)
        active &= ok & ~small
    return lam[0] if single else lam


def batch_mce_irl_damped(
    mdp: TabularMDP,
    mu_demo: Tensor,
    starts: Tensor,
    *,
    weights: Tensor | None = None,
    lam0: Tensor | None = None,
    max_iter: int = 200,
    tol: float = 1e-9,
    horizon: int | None = None,
) -> Tensor:
    """One batch MCE-IRL fit to convergence by Newton's method with Levenberg-Marquardt damping.

    For fits whose optimum lies far out along weakly curved directions (a nearly deterministic
    expert explained by many features: Taxi's 500 one-hot weights, ``||lambda*|| ~ 270``), where
    :func:`batch_mce_irl_newton` (which treats eigenvalues below ``1e-9`` of the largest as zero)
    stops early (there the gradient lies along directions of nearly zero curvature) and L-BFGS
    crawls (on Taxi it stops at ``max |g| ~ 3e-6`` after 45 s; this reaches ``1e-9`` in about 8 s).
    Each step is ``p = (H + nu h_max I)^{-1} g`` in ``H``'s eigenbasis (``h_max`` its largest
    eigenvalue), leaving out the flat directions along which ``g`` is rounding (those no policy
    sees: the iterates stay in ``lam0`` plus the span the gradients reach, as L-BFGS's do), and is
    accepted when the objective gains at least a quarter of what the quadratic model predicts;
    ``nu`` then shrinks 3x, else grows 4x and the step is retried. Quadratic near the optimum.
    Soft VI is warm-started from the last kept evaluation's values.

    Args:
        mu_demo: ``(K, d)`` demonstrations' (mean) feature counts per start; starts ``(K,)``;
            weights ``(K,)`` (default uniform); lam0 ``(d,)`` (default 0).
        max_iter: accepted-or-retried steps at most.
        tol: stop once ``max |g| <= tol`` (the gradient ``mu_demo - mu^{pi_lambda}``, weighted).
        horizon: ``None`` or ``H``, as for :func:`batch_mce_irl`.

    Returns:
        ``(d,)`` the fitted parameters.
    """
    lam, target, start_w, single = _fit_problem(mdp, mu_demo, starts, weights, lam0)
    if not single:
        raise ValueError(f"mu_demo, lam0: expected one fit ((K, d) and (d,)), got {tuple(mu_demo.shape)} and "
                         f"{None if lam0 is None else tuple(lam0.shape)}")
    rel = 1e-9 if mdp.dtype == torch.float64 else 1e-4
    eps = torch.finfo(mdp.dtype).eps
    warm: dict = {}
    nu = 1e-3
    f, g, H = _mce_newton_parts(mdp, lam, target, start_w, warm, horizon=horizon)
    for _ in range(max_iter):
        if float(g.abs().max()) <= tol:
            break
        evals, evecs = torch.linalg.eigh(H[0])
        top = float(evals.amax().clamp_min(1e-300))
        coef = evecs.T @ g[0]  # g in H's eigenbasis
        # Flat directions are followed where the gradient points along them (the optimum lies out
        # there), not where its component is rounding (directions no policy ever sees).
        move = (evals > rel * top) | (coef.abs() > 1e3 * eps * float(g.norm()))
        p = evecs @ torch.where(move, coef / (evals.clamp_min(0) + nu * top), 0.0)
        pred = float(g[0] @ p - 0.5 * p @ H[0] @ p)
        kept = warm.get("V")
        f_new, _ = _mce_objective(mdp, lam + p, target, start_w, warm, horizon=horizon)
        gain = float(f_new - f)
        if gain >= 0.25 * pred or (gain >= 0 and pred <= 1e3 * eps * max(1.0, abs(float(f)))):
            lam = lam + p
            nu = max(nu / 3, 1e-12)
            f, g, H = _mce_newton_parts(mdp, lam, target, start_w, warm, horizon=horizon)
        else:
            nu *= 4
            if kept is not None:  # start the next trial from the kept point's values, not the rejected one's
                warm["V"] = kept
    return lam[0]


def dual_objective(mdp: TabularMDP, reward: Tensor, rho_target: Tensor, start: Tensor) -> Tensor:
    """``<R, rho_target> - <start, V_soft^R>``: the causal log-likelihood up to a constant, per run.

    For demonstrations with occupancy ``rho_target`` from ``start`` the log-likelihood telescopes
    to this (exactly for deterministic transitions, in expectation otherwise), and its gradient
    in ``R`` is ``rho_target - rho^{pi_R, start}``.

    Args: ``reward (..., S)``, ``rho_target (..., S)``, ``start (S,)``. Returns ``(...)``.
    """
    V = soft_value_iteration(mdp, reward).V
    return (reward * rho_target).sum(-1) - V @ start


def batch_fit(mdp: TabularMDP, reward_fn, theta0: Tensor, rho_target: Tensor, start: Tensor, *,
              lr: float = 1.0, iters: int = 200, optimizer: str = "lbfgs", tol: float = 1e-9) -> Tensor:
    """Batch MCE-IRL for a reward module: maximise the causal log-likelihood of the target occupancy.

    The gradient is ``J^T (rho_target - rho^{pi_theta, start})``: ``rho_target`` is the
    demonstrations' mean occupancy (or the expert's exact occupancy from ``start``).

    Args:
        theta0: ``(P,)`` or ``(R, P)`` initial parameters.
        rho_target: ``(S,)`` or ``(R, S)`` target occupancy.
        start: ``(S,)`` start distribution of the demonstrations.
        optimizer: ``"lbfgs"`` (to convergence: ``iters`` iterations at most, step ``lr``; one fit
            per run, at set-up), or ``"adam"`` / ``"sgd"`` (``iters`` full-batch steps of size
            ``lr``, all runs at once).
        tol: stop once every run's gradient norm is below ``tol``.

    Returns:
        the fitted parameters, shaped as ``theta0``.
    """
    if optimizer not in FIT_OPTIMIZERS:
        raise ValueError(f"reward.fit.optimizer: unknown {optimizer!r}; expected one of {FIT_OPTIMIZERS}")
    single = theta0.dim() == 1
    theta = (theta0.unsqueeze(0) if single else theta0).detach().clone()
    target = rho_target.expand(theta.shape[0], -1)
    if optimizer == "lbfgs":
        # Set-up only, one fit per run: L-BFGS's line search couples whatever it is given.
        theta = torch.stack([
            maximise(autograd_loss(lambda x, rho=rho: -dual_objective(mdp, reward_fn(x), rho, start)), th,
                     optimizer="lbfgs", lr=lr, max_iter=iters, tol=tol).params
            for th, rho in zip(theta, target)])
        return theta[0] if single else theta

    def closed_form(theta: Tensor) -> tuple[Tensor, Tensor, dict]:
        """Minus the log-likelihood and its gradient ``J^T (rho^pi - rho_target)``, for all runs at once."""
        r = reward_fn(theta).detach()
        sol = soft_value_iteration(mdp, r)
        rho_pi = occupancy_from(mdp, sol.policy.detach(), start.expand_as(target))
        loss = -((r * target).sum(-1) - (sol.V.detach() * start).sum(-1)).sum()  # start: (S,) or one per run
        return loss, reward_fn.vjp(theta, rho_pi - target), {}

    theta = maximise(closed_form, theta, optimizer=optimizer, lr=lr, max_iter=iters, tol=tol).params
    return theta[0] if single else theta


# ----------------------------------------------------------------------------- pre-training


def expert_samples(mdp: TabularMDP, expert_policy: Tensor, starts: Tensor, summarise: Callable[[TabularMDP, Demonstrations], Tensor],
                   *, runs: int, per_start: int, horizon: int, streams) -> Tensor:
    """``(R, K, N, X)``: ``summarise`` (feature counts ``X = d``, or occupancies ``X = S``) of
    ``N = per_start`` expert demonstrations from each of ``starts (K,)``, drawn from each run's stream."""
    if streams is None:
        raise ValueError("pre-training: sampled demonstrations (learner.init.demos_per_task > 0) need run streams")
    u = streams.uniform(len(starts) * per_start, horizon, 2)  # (R, K*N, H, 2)
    rep = starts.repeat_interleave(per_start).repeat(runs)
    demos = sample_trajectories(mdp, expert_policy, rep, horizon=horizon, uniforms=u.reshape(-1, horizon, 2),
                                time_indexed=expert_policy.dim() == 3)
    return summarise(mdp, demos).reshape(runs, len(starts), per_start, -1)


def pretrain(fit: Callable[[Tensor], Tensor], exact: Callable[[], Tensor], sample: Callable[[], Tensor], *,
             runs: int, per_start: int) -> Tensor:
    """``params_1 (R, P)``: the learner's initial skills, batch MCE-IRL on the initial tasks' start states.

    ``per_start = 0`` fits the expert's exact statistics ``exact() (K, X)`` once, for every run;
    ``> 0`` fits each run's own sampled demonstrations ``sample() (R, K, N, X)``. ``fit`` is the
    learner family's batch MCE-IRL, taking either shape.
    """
    if per_start <= 0:
        return fit(exact()).expand(runs, -1).clone()
    return fit(sample())


def pretrain_linear(mdp: TabularMDP, target, starts: Tensor, *, runs: int, method: str = "newton", lr: float = 0.5,
                    iters: int = 300, radius: float = float("inf"), demos_per_task: int = 0, horizon: int = 10,
                    streams=None, model_horizon: int | None = None) -> Tensor:
    """``lambda_1 (R, d)``: batch MCE-IRL from 0 on ``starts (K,)`` (every lane of the initial tasks).

    ``method="newton"`` (:func:`batch_mce_irl_newton`), ``"lbfgs"`` (:func:`batch_mce_irl_lbfgs`,
    ``torch.optim``) or ``"damped"`` (:func:`batch_mce_irl_damped`) fits to convergence (the learner
    fully has those skills; they agree to their tolerances), then projects onto Omega; ``"gradient"`` runs ``iters`` projected gradient steps of size ``lr`` (a partial fit).
    What it fits: the expert's exact feature expectations ``target.mu_expert`` there, or
    ``demos_per_task`` sampled demonstrations per start state (see :func:`pretrain`), each
    ``horizon`` steps long. ``model_horizon=H`` fits the ``H``-step model (:class:`FiniteHorizonMCEIRL`'s;
    the expert's policy is then time-indexed).
    """
    if method not in BATCH_METHODS:
        raise ValueError(f"learner.init.method: unknown {method!r}; expected one of {BATCH_METHODS}")
    if not len(starts):
        return torch.zeros(runs, mdp.num_features, dtype=mdp.dtype, device=mdp.device)

    def fit(mu: Tensor) -> Tensor:  # (K, d) or (R, K, N, d) -> (d,) or (R, d)
        if mu.dim() == 4:
            mu = mu.mean(2)
        # learner.init.iters is the gradient method's step count; Newton and L-BFGS run to
        # convergence within their own budgets. Newton fits every run at once, L-BFGS one per run.
        return batch_mce_irl(mdp, mu, starts, method=method, lr=lr, iters=iters if method == "gradient" else None,
                             radius=radius, horizon=model_horizon)

    return pretrain(fit, lambda: target.mu_expert[starts],
                    lambda: expert_samples(mdp, target.expert_policy, starts, discounted_feature_counts, runs=runs,
                                           per_start=demos_per_task, horizon=horizon, streams=streams),
                    runs=runs, per_start=demos_per_task)


def pretrain_neural(mdp: TabularMDP, reward_fn, expert_policy: Tensor, starts: Tensor, *, runs: int, lr: float = 1.0,
                    iters: int = 200, optimizer: str = "lbfgs", demos_per_task: int = 0, horizon: int = 10,
                    streams=None) -> Tensor:
    """``theta_1 (R, P)``: :func:`batch_fit` from ``reward_fn.theta0`` on ``starts (K,)``, to the
    expert's exact occupancies there or to sampled demonstrations' (see :func:`pretrain`)."""
    from .demonstrations import demo_occupancies
    from .evaluation import start_occupancies

    theta0 = reward_fn.theta0
    if not len(starts) or iters <= 0:
        return theta0.expand(runs, -1).clone()
    start = torch.zeros(mdp.num_states, dtype=mdp.dtype, device=mdp.device)
    start[starts] = 1.0 / len(starts)

    def fit(rho: Tensor) -> Tensor:  # (K, S) or (R, K, N, S)
        if rho.dim() == 2:
            return batch_fit(mdp, reward_fn, theta0, rho.mean(0), start, lr=lr, iters=iters, optimizer=optimizer)
        rho = rho.reshape(rho.shape[0], -1, rho.shape[-1]).mean(1)
        return batch_fit(mdp, reward_fn, theta0.expand(runs, -1), rho, start, lr=lr, iters=iters, optimizer=optimizer)

    return pretrain(fit, lambda: start_occupancies(mdp, expert_policy, starts),
                    lambda: expert_samples(mdp, expert_policy, starts, demo_occupancies, runs=runs,
                                           per_start=demos_per_task, horizon=horizon, streams=streams),
                    runs=runs, per_start=demos_per_task)
