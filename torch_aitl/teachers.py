"""Teachers: who picks the learner's next (start state, demonstration), for ``R`` runs at once.

* :class:`AgnosticTeacher` (Algorithm 3): ``xi_t ~ (pi^E, M)``, start state from ``P0``.
* :class:`AssistiveTeacher` (Algorithm 4): scores every candidate of a pool with objective (6),
  ``eta^2 ||mu^{pi_t,s} - mu^xi||^2 - 2 eta <lambda_t - lambda*, mu^{pi_t,s} - mu^xi>``, in one
  tensor evaluation (:func:`score_pool`) and gives the argmin.
* :class:`SyntheticTeacher`: gives ``mu^syn = mu^{pi_t,s} - beta (lambda_t - lambda*)`` itself
  (the ``Delta = 0`` bound of Theorem 2; ``beta = 1/eta`` lands on ``lambda*`` in one step).
* :class:`BlackboxTeacher`: does not see ``lambda_t``; demonstrates (a fresh expert trajectory)
  from the start state where the learner's value under the true reward falls furthest short of
  the expert's.
* :class:`NeuralAssistiveTeacher`: Algorithm 4 for a learner whose reward is a module
  (``learner.needs_occupancy``): objective (6) with ``g_xi = J^T (rho^{pi_t, s} - rho^xi)``,
  scored for a whole pool without one gradient per candidate (:func:`score_pool_neural`).

* :class:`CurriculumTeacher` (Yengera et al., NeurIPS 2021): reads only ``pi_t``; gives the
  demonstration (or start state) with the highest difficulty ratio ``P(xi | pi^E) / P(xi | pi_t)``.
* :class:`LimitedFeedbackTeacher` (``assistive`` with ``feedback="rollouts"``): Algorithm 4 scored
  with estimates of ``lambda_t`` and ``eta`` from rollouts of the learner's policy.

:func:`make_teacher` builds any of them by name, for the learner the context is made for.
Definitions, sources and the choices made: docs/teachers.md.

Randomness comes from :class:`RunStreams`, one seeded stream per run, drawn up front, so a run's
choices do not depend on which other runs share its batch.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from .demonstrations import Demonstrations, inverse_cdf, sample_feature_counts
from .config import (
    CURRICULUM_AGGREGATES, CURRICULUM_EXPERTS, CURRICULUM_VARIANTS, TEACHERS as SCHEMAS, AgnosticConfig,
    AssistiveConfig, BlackboxConfig, CurriculumConfig, SyntheticConfig, TeacherConfig,
)
from .evaluation import occupancy_from, start_occupancies
from .learners import Learner, LinearWarmStart, learning_rate, project_ball, projected_ascent
from .mdp import TabularMDP, Tensor
from .planning import value_iteration
from .targets import Target

__all__ = [
    "Teacher", "AgnosticTeacher", "AssistiveTeacher", "SyntheticTeacher", "BlackboxTeacher", "NeuralAssistiveTeacher",
    "CurriculumTeacher", "LimitedFeedbackTeacher", "Choice", "RunStreams", "TeachingContext", "TEACHERS", "TeacherSpec",
    "register_teacher", "make_teacher", "score_pool", "score_pool_neural", "synthetic_fit", "trajectory_log_likelihood",
]

#: Bytes of uniforms an expert pool draws at a time (:meth:`Teacher._expert_pool`): its memory
#: beyond the pool itself is about this, whatever the number of runs, candidates and the horizon.
POOL_CHUNK_BYTES = 128 << 20


class RunStreams:
    """Independent random streams, one per run id, from one experiment seed.

    Run ``r``'s stream is seeded by ``SeedSequence(seed, spawn_key=(r,))``, so run ``r`` draws the
    same numbers whether it runs alone or among 29 others.
    """

    def __init__(self, seed: int, run_ids, device="cpu") -> None:
        self.seed = int(seed)
        self.run_ids = [int(r) for r in run_ids]
        self.device = device
        self._gens = []
        for r in self.run_ids:
            state = np.random.SeedSequence(self.seed, spawn_key=(r,)).generate_state(2, dtype=np.uint32)
            self._gens.append(torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1])))

    def uniform(self, *shape: int) -> Tensor:
        """``(R, *shape)`` float64 uniforms in ``[0, 1)``, row ``i`` from run ``run_ids[i]``'s stream.

        A loop over runs, but only at set-up: teachers draw everything they need up front.
        """
        return torch.stack([torch.rand(shape, generator=g, dtype=torch.float64) for g in self._gens]).to(self.device)

    def state_dict(self) -> list:
        return [g.get_state() for g in self._gens]

    def load_state_dict(self, states: list) -> None:
        for g, s in zip(self._gens, states):
            g.set_state(s)


@dataclass
class Choice:
    """A teacher's pick for every run.

    Attributes:
        starts: ``(R,)`` start state indices ``s_{t,0}``.
        mu_xi: ``(R, d)`` the demonstrations' feature counts ``mu^{xi_t}``.
        extras: per-run diagnostics ``(R,)`` (e.g. ``delta``, ``beta``, ``objective``).
        rho_xi: ``(R, S)`` the demonstrations' discounted state occupancies, for learners whose
            reward is not linear in the features (``None`` unless the context asks for them).
    """

    starts: Tensor
    mu_xi: Tensor
    extras: dict = field(default_factory=dict)
    rho_xi: Tensor | None = None


def score_pool(mu_pi: Tensor, mu_pool: Tensor, lam_gap: Tensor, eta: float | Tensor) -> Tensor:
    """Objective (6) for every candidate of every run, in one tensor evaluation.

    Args:
        mu_pi: ``(R, K, d)`` learner's ``mu^{pi_t, s_k}`` at each candidate start state.
        mu_pool: ``(R, K, M, d)`` candidates' ``mu^xi`` (``M`` per start state).
        lam_gap: ``(R, d)`` ``lambda_t - lambda*``.
        eta: the learner's ``eta_t``, or ``(R,)`` one per run (a teacher's estimates).

    Returns:
        ``(R, K, M)`` objective values (lower is better).
    """
    diff = mu_pi.unsqueeze(-2) - mu_pool  # (R, K, M, d)
    # eta^2 ||diff||^2 - 2 eta <diff, gap> = <diff, eta^2 diff - 2 eta gap>: one product, one sum.
    if isinstance(eta, Tensor):
        e = eta[:, None, None, None]
        lin = diff * e**2 - 2 * e * lam_gap[..., None, None, :]
    else:
        lin = torch.add(diff * eta**2, lam_gap[..., None, None, :], alpha=-2 * eta)
    return (diff * lin).sum(-1)


def synthetic_fit(grad: Tensor, lam_gap: Tensor, eta: float) -> tuple[Tensor, Tensor]:
    """How far a demonstration is from the synthetic optimum (eq. 7).

    With ``grad = mu^{pi_t,s} - mu^xi``, ``mu^syn = mu^{pi_t,s} - beta lam_gap``; ``beta`` is chosen
    in ``[0, 1/eta]`` to minimise ``delta = ||mu^xi - mu^syn|| = ||beta lam_gap - grad||``.

    Args: ``grad (R, d)``, ``lam_gap (R, d)``. Returns ``(beta (R,), delta (R,))``.
    """
    denom = (lam_gap * lam_gap).sum(-1)
    beta = torch.where(denom > 0, (grad * lam_gap).sum(-1) / denom.clamp_min(1e-300), torch.zeros_like(denom))
    beta = beta.clamp(0.0, 1.0 / eta)
    delta = (beta[:, None] * lam_gap - grad).norm(dim=-1)
    return beta, delta


@dataclass
class TeachingContext:
    """What every teacher is built from.

    ``occupancy``: ``(mdp, demos) -> (N, S)`` state occupancies of demonstrations
    (:func:`torch_aitl.demonstrations.demo_occupancies`); set for learners that need
    ``Choice.rho_xi`` (``learner.needs_occupancy``); ``None`` gives feature counts only.
    """

    mdp: TabularMDP
    target: Target
    start_states: Tensor  # (K,) candidate start states (the support of P0)
    horizon: int
    steps: int
    streams: RunStreams
    occupancy: Callable[[TabularMDP, Demonstrations], Tensor] | None = None


class Teacher:
    """The teacher interface: ``choose(learner, t)`` returns a :class:`Choice` for all runs.

    ``averaged_output``: whether the learner's output is its averaged parameters (Algorithm 3)
    rather than its last policy (Algorithm 4). ``state_dict`` / ``load_state_dict``: what a
    checkpoint needs beyond the run streams (nothing, for teachers that pre-draw everything).
    """

    name = "teacher"
    extra_names: tuple[str, ...] = ()  # per-run diagnostics in Choice.extras, logged as columns
    averaged_output = False

    def __init__(self, ctx: TeachingContext) -> None:
        self.ctx = ctx

    @property
    def runs(self) -> int:
        return len(self.ctx.streams.run_ids)

    def choose(self, learner: Learner, t: int) -> Choice:
        raise NotImplementedError

    def _expert_demos(self, starts: Tensor, u: Tensor) -> tuple[Tensor, Tensor | None]:
        """Fresh expert trajectories from ``starts (N,)`` with uniforms ``u (N, H, 2)``: their feature
        counts ``(N, d)`` and, when the context asks for them, occupancies ``(N, S)`` (else ``None``)."""
        occ = self.ctx.occupancy
        expert = self.ctx.target.expert_policy  # (S, A), or (H, S, A) on the H-step model
        mu, demos = sample_feature_counts(self.ctx.mdp, expert, starts, horizon=self.ctx.horizon, uniforms=u,
                                          keep=occ is not None, time_indexed=expert.dim() == 3)
        return mu, None if occ is None else occ(self.ctx.mdp, demos)

    def _expert_pool(self, per_start: int, *, trajectories: bool = False
                     ) -> tuple[tuple[Tensor, Tensor] | None, Tensor, Tensor | None]:
        """``per_start`` expert rollouts from every candidate start state, for every run, drawn once from
        the run's stream: their feature counts ``(R, K, M, d)``, occupancies ``(R, K, M, S)`` (``None``
        unless the context asks) and, if ``trajectories``, the trajectories as ``sa (R, K M, H)``
        (``s_tau * A + a_tau`` as ``int32``, 0 in padding) and ``lengths (R, K M)`` (else ``None``).

        Drawn in chunks of :data:`POOL_CHUNK_BYTES` of uniforms (the next rows of every run's stream:
        the same numbers as one draw), each summed while sampling (:func:`sample_feature_counts`), so
        the memory is the outputs plus one chunk, not every trajectory (``R K M (H + 1)`` states).
        """
        ctx = self.ctx
        mdp, K, R, H = ctx.mdp, ctx.start_states, self.runs, ctx.horizon
        starts = K.repeat_interleave(per_start)  # (P,) with P = K*M
        P, d = starts.numel(), mdp.num_features
        z = dict(dtype=mdp.dtype, device=mdp.device)
        mu = torch.empty(R, P, d, **z)
        rho = None if ctx.occupancy is None else torch.empty(R, P, mdp.num_states, **z)
        code_dtype = torch.int32 if mdp.num_states * mdp.num_actions < 2**31 else torch.long  # half the bytes
        sa = torch.zeros(R, P, H, dtype=code_dtype, device=mdp.device) if trajectories else None
        lengths = torch.zeros(R, P, dtype=torch.long, device=mdp.device) if trajectories else None
        rows = max(1, POOL_CHUNK_BYTES // (16 * R * H))  # rows of every run per chunk: 2 float64 per step
        for a in range(0, P, rows):
            b = min(P, a + rows)
            u = ctx.streams.uniform(b - a, H, 2)  # (R, b - a, H, 2): the next rows of each run's stream
            mu_c, demos = sample_feature_counts(mdp, ctx.target.expert_policy, starts[a:b].repeat(R), horizon=H,
                                                uniforms=u.reshape(-1, H, 2), keep=trajectories or rho is not None,
                                                time_indexed=ctx.target.expert_policy.dim() == 3)
            mu[:, a:b] = mu_c.reshape(R, b - a, d)
            if rho is not None:
                rho[:, a:b] = ctx.occupancy(mdp, demos).reshape(R, b - a, -1)
            if trajectories:
                code = demos.states[:, :-1].clamp_min(0) * mdp.num_actions + demos.actions.clamp_min(0)
                sa[:, a:b] = code.reshape(R, b - a, H)
                lengths[:, a:b] = demos.lengths.reshape(R, b - a)
        pool = (sa, lengths) if trajectories else None
        shape = (R, len(K), per_start, -1)
        return pool, mu.reshape(shape), None if rho is None else rho.reshape(shape)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass

    def summary(self) -> dict:
        """What the teacher has to say about the run, for ``summary.json`` (numbers)."""
        return {}


#: Consecutive steps in which no candidate lowers objective (6) before the assistive teacher warns.
OVERSHOOT_STEPS = 5


class AgnosticTeacher(Teacher):
    """Algorithm 3: a random expert demonstration from a random start state ``s ~ P0``."""

    name = "agnostic"
    averaged_output = True

    def __init__(self, ctx: TeachingContext) -> None:
        super().__init__(ctx)
        H = ctx.horizon
        self._u = ctx.streams.uniform(ctx.steps, 1 + 2 * H)  # (R, T, 1 + 2H)
        self._drawn = None
        if ctx.occupancy is None:
            # The demonstrations do not depend on the learner: draw all T x R of them in one batch
            # (the same numbers, row for row, as drawing them step by step).
            R, T = self.runs, ctx.steps
            u = self._u.transpose(0, 1).reshape(T * R, -1)  # row t * R + r
            starts = inverse_cdf(ctx.mdp.initial.expand(T * R, -1), u[:, 0])
            mu, _ = self._expert_demos(starts, u[:, 1:].reshape(T * R, -1, 2))
            self._drawn = starts.reshape(T, R), mu.reshape(T, R, -1)

    def choose(self, learner, t):
        if self._drawn is not None:
            return Choice(self._drawn[0][t - 1], self._drawn[1][t - 1])
        u = self._u[:, t - 1]
        p0 = self.ctx.mdp.initial.expand(self.runs, -1)
        starts = inverse_cdf(p0, u[:, 0])
        mu, rho = self._expert_demos(starts, u[:, 1:].reshape(self.runs, -1, 2))
        return Choice(starts, mu, rho_xi=rho)


class BlackboxTeacher(Teacher):
    """Blackbox: demonstrate where the learner's true-reward value falls furthest short of the expert's."""

    name = "blackbox"
    extra_names = ("value_shortfall",)

    def __init__(self, ctx: TeachingContext) -> None:
        super().__init__(ctx)
        self._u = ctx.streams.uniform(ctx.steps, 2 * ctx.horizon)

    def choose(self, learner, t):
        K = self.ctx.start_states
        if learner.stats.value is None:
            raise ValueError("blackbox teacher: the learner must report values under the true reward (eval_reward)")
        gap = self.ctx.target.expert_value[K] - learner.stats.value[:, K]  # (R, K)
        starts = K[gap.argmax(-1)]
        mu, rho = self._expert_demos(starts, self._u[:, t - 1].reshape(self.runs, -1, 2))
        return Choice(starts, mu, {"value_shortfall": gap.amax(-1)}, rho_xi=rho)


class SyntheticTeacher(Teacher):
    """The unconstrained optimum of (6): ``mu^syn = mu^{pi_t,s} - beta (lambda_t - lambda*)``."""

    name = "synthetic"
    extra_names = ("beta", "delta")

    def __init__(self, ctx: TeachingContext, beta: float | None = SyntheticConfig.beta) -> None:
        super().__init__(ctx)
        if beta is not None and beta < 0:
            raise ValueError(f"teacher.beta: expected >= 0 (or null for 1/eta), got {beta}")
        if ctx.occupancy is not None:
            raise ValueError("synthetic teacher: mu^syn is not a demonstration and has no state occupancy; "
                             "it teaches linear rewards only")
        self.beta = beta
        self._u = ctx.streams.uniform(ctx.steps)

    def choose(self, learner, t):
        eta = learner.eta_t()
        beta = 1.0 / eta if self.beta is None else self.beta
        # Objective (6) at mu^syn does not depend on s: take s ~ P0.
        starts = inverse_cdf(self.ctx.mdp.initial.expand(self.runs, -1), self._u[:, t - 1])
        gap = learner.params - self.ctx.target.params_star
        rows = torch.arange(self.runs, device=gap.device)
        mu_syn = learner.stats.mu[rows, starts] - beta * gap
        zeros = torch.zeros(self.runs, dtype=gap.dtype, device=gap.device)
        return Choice(starts, mu_syn, {"beta": zeros + beta, "delta": zeros})


class AssistiveTeacher(Teacher):
    """Algorithm 4: the argmin of objective (6) over a pool of (start state, demonstration).

    Args:
        demos_per_start: ``N`` sampled expert demonstrations per start state (per run).
        include_expected: also offer the exact ``mu^{pi^E, s}`` of every start state.

    When the context asks for occupancies, ``rho_pool (R, K, M, S)`` holds each candidate's
    ``rho^xi`` (the exact ``rho^{pi^E, s}`` for the expected entry), else it is ``None``.
    """

    name = "assistive"
    extra_names = ("objective", "beta", "delta")

    def __init__(self, ctx: TeachingContext, demos_per_start: int = AssistiveConfig.demos_per_start,
                 include_expected: bool = AssistiveConfig.include_expected) -> None:
        super().__init__(ctx)
        if demos_per_start < 0 or (demos_per_start == 0 and not include_expected):
            raise ValueError(
                f"teacher.demos_per_start: expected >= 1 (or 0 with teacher.include_expected), got {demos_per_start}"
            )
        K = ctx.start_states
        R, S = self.runs, ctx.mdp.num_states
        parts, rho_parts = [], []
        if demos_per_start > 0:
            _, mu, rho = self._expert_pool(demos_per_start)
            parts.append(mu)
            if rho is not None:
                rho_parts.append(rho)
        if include_expected:
            parts.append(ctx.target.mu_expert[K].expand(R, -1, -1).unsqueeze(2))
            if ctx.occupancy is not None:
                onehot = torch.nn.functional.one_hot(K, S).to(ctx.mdp.dtype)
                rho_e = occupancy_from(ctx.mdp, ctx.target.expert_policy, onehot)  # (K, S)
                rho_parts.append(rho_e.expand(R, -1, -1).unsqueeze(2))
        self.mu_pool = torch.cat(parts, dim=2)  # (R, K, M, d)
        self.rho_pool = torch.cat(rho_parts, dim=2) if rho_parts else None  # (R, K, M, S)
        # Steps whose best candidate still has objective (6) > 0 (the distance grows whatever is
        # taught: the step size is too large), in all and in a row, per run (R,).
        self.overshoot_steps = torch.zeros(R, dtype=torch.long, device=ctx.mdp.device)
        self.overshoot_streak = torch.zeros(R, dtype=torch.long, device=ctx.mdp.device)
        self.warned = False

    @property
    def pool_size(self) -> int:
        return int(self.mu_pool.shape[1] * self.mu_pool.shape[2])

    def _best_candidate(self, mu_pi: Tensor, gap: Tensor, eta) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The argmin of objective (6) over each run's pool.

        Args: ``mu_pi (R, K, d)``, ``gap (R, d)`` = ``lambda - lambda*``, ``eta`` a float or ``(R,)``.
        Returns: ``obj (R, K*M)``, ``best (R,)`` (flat index), its start ``k (R,)`` and sample
        ``m (R,)``, and its feature counts ``mu_xi (R, d)``.
        """
        obj = score_pool(mu_pi, self.mu_pool, gap, eta).flatten(1)  # (R, K*M)
        best = obj.argmin(-1)
        M = self.mu_pool.shape[2]
        k, m = best // M, best % M
        mu_xi = self.mu_pool[torch.arange(self.runs, device=gap.device), k, m]
        return obj, best, k, m, mu_xi

    def choose(self, learner, t):
        K = self.ctx.start_states
        eta = learner.eta_t()
        gap = learner.params - self.ctx.target.params_star  # (R, d)
        mu_pi = learner.stats.mu[:, K]  # (R, K, d)
        obj, best, k, m, mu_xi = self._best_candidate(mu_pi, gap, eta)
        rows = torch.arange(self.runs, device=gap.device)
        beta, delta = synthetic_fit(mu_pi[rows, k] - mu_xi, gap, eta)
        rho_xi = None if self.rho_pool is None else self.rho_pool[rows, k, m]
        self._note_overshoot(obj[rows, best], learner, t)
        return Choice(K[k], mu_xi, {"objective": obj[rows, best], "beta": beta, "delta": delta}, rho_xi=rho_xi)

    def _note_overshoot(self, best: Tensor, learner, t: int) -> None:
        """Count the runs whose best objective (6) ``best (R,)`` is positive; warn once (a
        ``RuntimeWarning``, on stderr by default) when one has been for :data:`OVERSHOOT_STEPS` steps in a row."""
        over = best > 0
        self.overshoot_steps += over
        self.overshoot_streak = (self.overshoot_streak + 1) * over
        if not self.warned and int(self.overshoot_streak.max()) >= OVERSHOOT_STEPS:
            self.warned = True
            eta = learner.eta_t()
            warnings.warn(f"assistive teacher: no candidate lowers objective (6) for {OVERSHOOT_STEPS} steps in a row "
                          f"(step {t}, {int(over.sum())} of {self.runs} runs): every demonstration moves the learner "
                          f"away from lambda*, the step size is too large; try learner.eta={eta / 10:.3g} "
                          f"(now {eta:.3g}) or learner.eta=auto", RuntimeWarning, stacklevel=2)

    def state_dict(self) -> dict:
        return {"overshoot_steps": self.overshoot_steps.clone(), "overshoot_streak": self.overshoot_streak.clone(),
                "warned": int(self.warned)}

    def load_state_dict(self, state: dict) -> None:
        if "overshoot_steps" in state:  # checkpoints from before the count have none
            self.overshoot_steps = state["overshoot_steps"].clone()
            self.overshoot_streak = state["overshoot_streak"].clone()
            self.warned = bool(state["warned"])

    def summary(self) -> dict:
        """``overshoot_steps_mean``: the steps per run in which no candidate lowered objective (6)."""
        return {"overshoot_steps_mean": float(self.overshoot_steps.double().mean())}


def score_pool_neural(rho_pi: Tensor, rho_pool: Tensor, j_gap: Tensor, gram: Tensor, eta: float
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """Objective (6) for a reward module, every candidate of every run, one tensor evaluation.

    With ``diff = rho^{pi_t, s_k} - rho^{xi_km}`` and ``g = J^T diff``:
    ``eta^2 ||g||^2 - 2 eta <theta_t - theta*, g>`` = ``eta^2 diff^T G diff - 2 eta diff . (J gap)``,
    so no candidate needs its own gradient: one JVP (``J gap``) and one Gram matrix ``G = J J^T``.

    Args:
        rho_pi: ``(R, K, S)`` learner's ``rho^{pi_t, s_k}`` at each candidate start state.
        rho_pool: ``(R, K, M, S)`` candidates' ``rho^xi``.
        j_gap: ``(R, S)`` ``J (theta_t - theta*)`` (a JVP).
        gram: ``(R, S, S)`` ``J J^T``.
        eta: the learner's ``eta_t``.

    Returns:
        ``(objective, sq_norm, inner)``, each ``(R, K, M)``: the objective (lower is better),
        ``||g||^2`` and ``<theta_t - theta*, g>``.
    """
    diff = rho_pi.unsqueeze(-2) - rho_pool  # (R, K, M, S)
    sq_norm = (torch.einsum("rkms,rst->rkmt", diff, gram) * diff).sum(-1)
    inner = torch.einsum("rkms,rs->rkm", diff, j_gap)
    return eta**2 * sq_norm - 2 * eta * inner, sq_norm, inner


class NeuralAssistiveTeacher(AssistiveTeacher):
    """Algorithm 4 for a reward module: the argmin over the pool of the generalised objective (6).

    The pool is :class:`AssistiveTeacher`'s (the same draws), with each candidate's occupancy
    ``rho^xi`` (``rho_pool (R, K, M, S)``). Per step: one occupancy solve for the learner's
    ``rho^{pi_t, s}`` at the ``K`` start states, one JVP, one Gram matrix. The learner must
    expose its reward as ``learner.reward_fn`` (a :class:`~torch_aitl.rewards.FunctionalReward`).

    Extras: ``objective``; ``beta`` and ``delta``, the eq.-(7) diagnostics in parameter space
    (``g^syn = beta (theta_t - theta*)``, ``delta = ||g_xi - g^syn||``).
    """

    def __init__(self, ctx: TeachingContext, demos_per_start: int = AssistiveConfig.demos_per_start,
                 include_expected: bool = AssistiveConfig.include_expected) -> None:
        if ctx.occupancy is None:
            raise ValueError("neural assistive teacher: the teaching context must give demonstrations' occupancies")
        super().__init__(ctx, demos_per_start=demos_per_start, include_expected=include_expected)

    def choose(self, learner, t):
        K = self.ctx.start_states
        eta = learner.eta_t()
        theta = learner.params
        gap = theta - self.ctx.target.params_star  # (R, P)
        rho_pi = start_occupancies(self.ctx.mdp, learner.stats.policy, K)  # (R, K, S)
        fn = learner.reward_fn
        obj, sq, inner = score_pool_neural(rho_pi, self.rho_pool, fn.jvp(theta, gap), fn.gram(theta), eta)
        obj = obj.flatten(1)
        best = obj.argmin(-1)
        M = self.rho_pool.shape[2]
        k, m = best // M, best % M
        rows = torch.arange(self.runs, device=gap.device)
        # Closest g^syn = beta * gap, beta in [0, 1/eta]: ||g - beta gap||^2 from the scores alone.
        sq, inner = sq.flatten(1)[rows, best], inner.flatten(1)[rows, best]
        gg = (gap * gap).sum(-1)
        beta = torch.where(gg > 0, inner / gg.clamp_min(1e-300), torch.zeros_like(gg)).clamp(0.0, 1.0 / eta)
        delta = (sq - 2 * beta * inner + beta**2 * gg).clamp_min(0).sqrt()
        return Choice(K[k], self.mu_pool[rows, k, m], {"objective": obj[rows, best], "beta": beta, "delta": delta},
                      rho_xi=self.rho_pool[rows, k, m])


def trajectory_log_likelihood(log_policy: Tensor, sa: Tensor, mask: Tensor) -> Tensor:
    """``sum_tau log pi(a_tau | s_tau)`` of every trajectory under every run's policy, one gather.

    Args:
        log_policy: ``(R, S, A)`` log-probabilities (finite: clamp zeros before the log).
        sa: ``(R, P, H)`` integer (``int32`` or ``long``), ``s_tau * A + a_tau`` (any index in padding).
        mask: ``(R, P, H)`` bool, the trajectories' real steps.

    Returns:
        ``(R, P)`` log-likelihoods (the transition probabilities, the same under every policy, left out).

    In chunks of trajectories of about :data:`POOL_CHUNK_BYTES` of gathered values, so the
    temporaries stay bounded whatever ``R P H`` (a long-horizon pool is itself that size).
    """
    R, P, H = sa.shape
    flat = log_policy.reshape(R, -1)
    out = torch.empty(R, P, dtype=log_policy.dtype, device=log_policy.device)
    rows = max(1, POOL_CHUNK_BYTES // (log_policy.element_size() * R * max(H, 1)))
    for a in range(0, P, rows):
        b = min(P, a + rows)
        ll = flat.gather(1, sa[:, a:b].reshape(R, -1).long()).reshape(R, b - a, H)
        out[:, a:b] = ll.masked_fill_(~mask[:, a:b], 0.0).sum(-1)
    return out


def _log(p: Tensor) -> Tensor:
    # Soft policies are 0 only where exp underflowed, a hard expert off its support (never on a
    # pool drawn from it): clamp so 0 * log 0 in the padding and such underflows stay finite.
    return p.clamp_min(torch.finfo(p.dtype).tiny).log()


class CurriculumTeacher(Teacher):
    """The curriculum teacher (Yengera, Devidze, Kamalaruban and Singla, NeurIPS 2021).

    Gives the pool's demonstration with the highest difficulty ratio, in log form
    ``sum_tau [log pi^E(a_tau|s_tau) - log pi_t(a_tau|s_tau)]`` (``variant="cur"``, the paper's CUR:
    likely under the expert, unlikely under the learner), or the learner's difficulty alone
    ``sum_tau -log pi_t(a_tau|s_tau)`` (``variant="learner"``, Cur-L: needs no expert policy). It
    reads only the learner's policy ``learner.stats.policy``, never its parameters or step size.

    Args:
        variant: ``"cur"`` | ``"learner"``.
        aggregate: ``"demo"`` gives the argmax rollout; ``"start"`` scores each start state by its
            rollouts together and teaches the expert's exact ``mu^{pi^E, s}`` from the best one, as
            the authors' car-world code: CUR by the sum of the ratios (``logsumexp`` of the log
            scores), Cur-L by the sum of the rollouts' ``-log pi_t`` (their scores summed).
        demos_per_start: ``M`` expert rollouts per candidate start state and run (the pool; the
            same draws as the assistive teacher's with the same ``demos_per_start``).
        expert: the ``pi^E`` of the ratio: ``"target"`` (the target's expert, soft or hard as
            ``expert.kind``) or ``"optimal"`` (the hard-optimal policy of the world's true reward,
            uniform over ties, whatever the expert and the reward model: the authors' ratio).

    Per step: one gather and one sum over the ``(R, K M, H)`` pool (:func:`trajectory_log_likelihood`).
    Extras: ``difficulty``, the chosen score.
    """

    name = "curriculum"
    extra_names = ("difficulty",)

    def __init__(self, ctx: TeachingContext, variant: str = CurriculumConfig.variant,
                 aggregate: str = CurriculumConfig.aggregate,
                 demos_per_start: int = CurriculumConfig.demos_per_start,
                 expert: str = CurriculumConfig.expert) -> None:
        super().__init__(ctx)
        if expert not in CURRICULUM_EXPERTS:
            raise ValueError(f"teacher.expert: unknown {expert!r}; expected one of {CURRICULUM_EXPERTS}")
        if variant not in CURRICULUM_VARIANTS:
            raise ValueError(f"teacher.variant: unknown {variant!r}; expected one of {CURRICULUM_VARIANTS}")
        if aggregate not in CURRICULUM_AGGREGATES:
            raise ValueError(f"teacher.aggregate: unknown {aggregate!r}; expected one of {CURRICULUM_AGGREGATES}")
        if isinstance(demos_per_start, bool) or not isinstance(demos_per_start, int) or demos_per_start < 1:
            raise ValueError(f"teacher.demos_per_start: expected an integer >= 1, got {demos_per_start!r}")
        self.variant, self.aggregate = variant, aggregate
        mdp, K, R = ctx.mdp, ctx.start_states, self.runs
        (self._sa, lengths), self.mu_pool, self.rho_pool = self._expert_pool(demos_per_start, trajectories=True)
        self._mask = torch.arange(ctx.horizon, device=lengths.device) < lengths.unsqueeze(-1)  # (R, P, H)
        # The expert does not change: its log-likelihood of every candidate, once.
        pi_e = ctx.target.expert_policy
        if expert == "optimal":
            r = ctx.target.true_reward
            pi_e = value_iteration(mdp, r, state_action=r.dim() == 2).policy
        log_e = _log(pi_e).expand(R, -1, -1)
        self._ell_expert = trajectory_log_likelihood(log_e, self._sa, self._mask)  # (R, P)
        if aggregate == "start":
            self._mu_start = ctx.target.mu_expert[K]  # (K, d)
            self._rho_start = None
            if ctx.occupancy is not None:
                onehot = torch.nn.functional.one_hot(K, mdp.num_states).to(mdp.dtype)
                self._rho_start = occupancy_from(mdp, ctx.target.expert_policy, onehot)  # (K, S)

    def scores(self, policy: Tensor) -> Tensor:
        """``(R, K, M)`` every candidate's score under the learner's policy ``(R, S, A)`` (higher: taught first)."""
        ell = trajectory_log_likelihood(_log(policy), self._sa, self._mask)  # (R, P)
        score = self._ell_expert - ell if self.variant == "cur" else -ell
        return score.reshape(self.mu_pool.shape[:3])

    def choose(self, learner, t):
        K = self.ctx.start_states
        score = self.scores(learner.stats.policy)
        rows = torch.arange(self.runs, device=K.device)
        if self.aggregate == "demo":
            M = score.shape[2]
            best = score.flatten(1).argmax(-1)
            k, m = best // M, best % M
            rho = None if self.rho_pool is None else self.rho_pool[rows, k, m]
            return Choice(K[k], self.mu_pool[rows, k, m], {"difficulty": score[rows, k, m]}, rho_xi=rho)
        # (R, K): CUR, log of the sum of the ratios; Cur-L, the sum of -log pi_t.
        agg = torch.logsumexp(score, -1) if self.variant == "cur" else score.sum(-1)
        k = agg.argmax(-1)
        rho = None if self._rho_start is None else self._rho_start[k]
        return Choice(K[k], self._mu_start[k], {"difficulty": agg[rows, k]}, rho_xi=rho)


class LimitedFeedbackTeacher(AssistiveTeacher):
    """Algorithm 4 without ``lambda_t`` and ``eta``: objective (6) scored with the teacher's estimates.

    Every step the teacher observes ``rollouts`` trajectories of the learner's current policy from
    start states ``s ~ P0`` (drawn from each run's stream), then:

    1. keeps two sufficient statistics with forgetting ``rho = forget``: the discounted feature
       counts ``c (R, d)`` and start-state counts ``h (R, S)`` of what it saw, and their weight ``Z (R,)``;
    2. estimates ``lambda_hat`` by projected gradient ascent (``fit_iters`` steps of ``fit_lr``, onto
       the learner's ``Omega``) on the causal log-likelihood of what it saw, whose gradient is
       ``c / Z - sum_s h_s / Z mu^{pi_lambda}(s)``, warm-started from the prediction
       ``Proj[lambda_hat_{t-1} - eta_hat f(t-1) g_hat_{t-1}]`` (it knows what it taught; the first
       estimate: ``init_iters`` steps from 0);
    3. estimates ``eta`` by least squares (over all steps: ``eta`` is constant) on ``D = lambda_hat_t - lambda_hat_{t-1}
       ~ -eta f(t-1) g_hat_{t-1}``, ``f`` the learner's schedule shape (``eta0`` until a step is seen;
       steps where the prediction left ``Omega`` are left out, the projection bends them);
    4. scores objective (6) with ``mu^{pi_hat}``, ``lambda_hat - lambda*`` and ``eta_hat f(t)``.

    It reads from the learner only ``stats.policy`` (to draw the rollouts), ``schedule`` and
    ``radius`` (the learner's family) and ``t``. The pool is the assistive teacher's (the same draws).
    Its estimates are its state (:meth:`state_dict`); the rollouts' randomness is the run streams'.
    Extras: ``objective`` (of the estimate), ``eta_hat``, ``lambda_hat_dist`` (``||lambda_hat - lambda*||``).
    """

    extra_names = ("objective", "eta_hat", "lambda_hat_dist")
    _STATE = ("lam_hat", "c", "h", "Z", "num", "den", "eta_hat", "g_prev", "keep_prev", "fit_scale")

    def __init__(self, ctx: TeachingContext, demos_per_start: int = AssistiveConfig.demos_per_start,
                 include_expected: bool = AssistiveConfig.include_expected, *,
                 rollouts: int = AssistiveConfig.rollouts, forget: float = AssistiveConfig.forget,
                 fit_iters: int = AssistiveConfig.fit_iters, init_iters: int = AssistiveConfig.init_iters,
                 fit_lr: float = AssistiveConfig.fit_lr, eta0: float = AssistiveConfig.eta0) -> None:
        if ctx.occupancy is not None:
            raise ValueError("teacher.feedback=rollouts: the teacher estimates a linear MCE-IRL learner; "
                             "expected reward=linear")
        super().__init__(ctx, demos_per_start=demos_per_start, include_expected=include_expected)
        for key, v, lo in (("rollouts", rollouts, 1), ("fit_iters", fit_iters, 0), ("init_iters", init_iters, 0)):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"teacher.{key}: expected an integer >= {lo}, got {v!r}")
        if not 0 <= forget < 1:
            raise ValueError(f"teacher.forget: expected a forgetting factor in [0, 1), got {forget!r}")
        for key, v in (("fit_lr", fit_lr), ("eta0", eta0)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"teacher.{key}: expected a positive finite number, got {v!r}")
        self.rollouts, self.forget, self.fit_iters, self.init_iters = rollouts, float(forget), fit_iters, init_iters
        self.fit_lr, self.eta0 = float(fit_lr), float(eta0)
        mdp, R, d = ctx.mdp, self.runs, ctx.mdp.num_features
        z = dict(dtype=mdp.dtype, device=mdp.device)
        self.lam_hat = torch.zeros(R, d, **z)
        self.c, self.h = torch.zeros(R, d, **z), torch.zeros(R, mdp.num_states, **z)
        self.Z, self.num, self.den = torch.zeros(R, **z), torch.zeros(R, **z), torch.zeros(R, **z)
        self.eta_hat = torch.full((R,), self.eta0, **z)
        self.g_prev = torch.zeros(R, d, **z)
        self.keep_prev = torch.zeros(R, dtype=torch.bool, device=mdp.device)
        self.fit_scale = torch.ones(R, **z)  # halved where a fit step lowered the likelihood (fit)
        self.t_prev = 0  # the step of the last choice (0: none yet)
        self._solve = LinearWarmStart(mdp)  # the estimate moves a little per step: warm-started soft VI

    def observe(self, policy: Tensor) -> tuple[Tensor, Tensor]:
        """Draw ``rollouts`` trajectories of ``policy (R, S, A)`` per run from ``s ~ P0``: their summed
        feature counts ``(R, d)`` and start-state counts ``(R, S)``."""
        mdp, R, n, H = self.ctx.mdp, self.runs, self.rollouts, self.ctx.horizon
        u = self.ctx.streams.uniform(n, 1 + 2 * H)  # (R, n, 1 + 2H)
        starts = inverse_cdf(mdp.initial.expand(R * n, -1), u[..., 0].reshape(-1))
        which = torch.arange(R, device=starts.device).repeat_interleave(n)  # rollout -> its run's policy row
        mu, _ = sample_feature_counts(mdp, policy, starts, horizon=H, uniforms=u[..., 1:].reshape(R * n, H, 2),
                                      which=which)
        mu = mu.reshape(R, n, -1).sum(1)
        hist = torch.zeros(R, mdp.num_states, dtype=mdp.dtype, device=mdp.device)
        hist.scatter_add_(1, starts.reshape(R, n), torch.ones(R, n, dtype=mdp.dtype, device=mdp.device))
        return mu, hist

    def fit(self, lam: Tensor, iters: int, radius: float) -> Tensor:
        """``iters`` projected gradient steps on the causal log-likelihood of what was seen, from ``lam (R, d)``.

        The step is ``fit_lr * fit_scale`` (``fit_scale (R,)`` starts at 1). Where the solve has
        soft values (an MDP with cycles, whose discounted counts can make ``fit_lr`` too long a
        step for the likelihood's curvature) the likelihood ``lam . c / Z - sum_s h_s / Z V(s)``
        (concave, with the gradient used) guards every step: a step that lowers it by more than
        ``1e-9`` relative is taken back and that run's ``fit_scale`` halved, for good. Where no
        step is taken back, and on MDPs of bounded depth, this is plain gradient ascent.
        """
        c, p = self.c / self.Z[:, None], self.h / self.Z[:, None]

        def gradient(lam: Tensor) -> tuple[Tensor, Tensor | None]:
            st = self._solve(lam)
            grad = c - torch.einsum("rs,rsd->rd", p, st.mu)  # (R, d)
            return grad, None if st.V is None else (lam * c).sum(-1) - (p * st.V).sum(-1)  # likelihood (R,)

        lam, self.fit_scale = projected_ascent(lam, gradient, lr=self.fit_lr, iters=iters, radius=radius,
                                               scale=self.fit_scale)
        return lam

    def choose(self, learner, t):
        mu_obs, hist = self.observe(learner.stats.policy)
        first = self.t_prev == 0
        rho = 0.0 if first else self.forget
        self.c, self.h, self.Z = rho * self.c + mu_obs, rho * self.h + hist, rho * self.Z + self.rollouts
        radius = learner.radius
        if first:
            lam = self.fit(torch.zeros_like(self.lam_hat), self.init_iters, radius)
        else:
            f_prev = learning_rate(learner.schedule, 1.0, self.t_prev)
            pred = self.lam_hat - (self.eta_hat * f_prev)[:, None] * self.g_prev
            keep = self.keep_prev & (pred.norm(dim=-1) < radius)
            lam = self.fit(project_ball(pred, radius), self.fit_iters, radius)
            # Least squares of D = -eta f g over every kept step: eta does not change, so nothing is forgotten.
            D = lam - self.lam_hat
            self.num = torch.where(keep, self.num - f_prev * (D * self.g_prev).sum(-1), self.num)
            self.den = torch.where(keep, self.den + f_prev**2 * (self.g_prev * self.g_prev).sum(-1), self.den)
            est = (self.num / self.den.clamp_min(torch.finfo(self.den.dtype).tiny)).clamp(self.eta0 / 100, 100 * self.eta0)
            self.eta_hat = torch.where(self.den > 0, est, self.eta_hat)
        self.lam_hat = lam
        K = self.ctx.start_states
        mu_pi = self._solve(lam).mu[:, K]  # (R, K, d): the teacher's pi_hat
        eta = self.eta_hat * learning_rate(learner.schedule, 1.0, t)
        gap = lam - self.ctx.target.params_star
        obj, best, k, m, mu_xi = self._best_candidate(mu_pi, gap, eta)
        rows = torch.arange(self.runs, device=gap.device)
        self.g_prev = mu_pi[rows, k] - mu_xi
        self.keep_prev = torch.ones_like(self.keep_prev)
        self.t_prev = t
        return Choice(K[k], mu_xi, {"objective": obj[rows, best], "eta_hat": self.eta_hat.clone(),
                                    "lambda_hat_dist": gap.norm(dim=-1)})

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k).clone() for k in self._STATE}, "t_prev": self.t_prev,
                **self._solve.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        for k in self._STATE:
            if k == "fit_scale" and k not in state:  # a checkpoint from before the step was guarded
                continue
            v = state[k]
            setattr(self, k, v.to(device=self.lam_hat.device, dtype=getattr(self, k).dtype))
        self.t_prev = int(state["t_prev"])
        self._solve.load_state_dict(state)


@dataclass(frozen=True)
class TeacherSpec:
    """A registered teacher: its config schema (``teacher=<name>``), the class that teaches a
    learner linear in the features, and the class that teaches one that needs occupancies
    (``None``: it cannot)."""

    schema: type[TeacherConfig]
    linear: type[Teacher]
    occupancy: type[Teacher] | None


#: name -> :class:`TeacherSpec` of every teacher, in the order they were registered.
TEACHERS: dict[str, TeacherSpec] = {}


def register_teacher(schema: type[TeacherConfig], linear: type[Teacher], occupancy: type[Teacher] | None) -> None:
    """Add a teacher: ``make_teacher`` builds it and its schema becomes the config option
    ``teacher=<schema().name>`` (:data:`torch_aitl.config.TEACHERS`). The one place to add one."""
    name = schema().name
    TEACHERS[name] = TeacherSpec(schema, linear, occupancy)
    SCHEMAS[name] = schema


register_teacher(AgnosticConfig, AgnosticTeacher, AgnosticTeacher)
register_teacher(AssistiveConfig, AssistiveTeacher, NeuralAssistiveTeacher)
register_teacher(SyntheticConfig, SyntheticTeacher, None)
register_teacher(BlackboxConfig, BlackboxTeacher, BlackboxTeacher)
register_teacher(CurriculumConfig, CurriculumTeacher, CurriculumTeacher)
# The assistive teacher's options that only its limited-feedback version (feedback=rollouts) reads.
_ROLLOUT_OPTIONS = ("rollouts", "forget", "fit_iters", "init_iters", "fit_lr", "eta0")


def make_teacher(name: str, ctx: TeachingContext, **options) -> Teacher:
    """Build a teacher by name (one of :data:`TEACHERS`) for the learner ``ctx`` is made for:
    a context with ``occupancy`` set teaches a learner that needs ``rho_xi``."""
    if name not in TEACHERS:
        raise ValueError(f"teacher.name: unknown teacher {name!r}; expected one of {list(TEACHERS)}")
    spec = TEACHERS[name]
    cls = spec.occupancy if ctx.occupancy is not None else spec.linear
    if name == "assistive":
        options = dict(options)
        feedback = options.pop("feedback", "omniscient")
        estimator = {k: options.pop(k) for k in _ROLLOUT_OPTIONS if k in options}
        if feedback == "rollouts":
            cls = LimitedFeedbackTeacher
            options.update(estimator)
        elif feedback != "omniscient":
            raise ValueError(f"teacher.feedback: unknown {feedback!r}; expected 'omniscient' or 'rollouts'")
    if cls is None:
        raise ValueError(f"teacher.name: the {name} teacher gives mu^syn, which has no state occupancy: "
                         "it teaches linear rewards only (reward=linear)")
    try:
        return cls(ctx, **options)
    except TypeError as err:
        raise ValueError(f"teacher ({name}): bad options {sorted(options)}: {err}") from err
