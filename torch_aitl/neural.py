"""MCE-IRL beyond linear rewards: the neural learner, its teaching target and the assistive teacher.

The reward is any module ``R_theta(phi(s))`` (:mod:`torch_aitl.rewards`), held as flat parameters
``theta (R, P)`` for ``R`` runs. With ``J = dR_theta / dtheta`` ``(S, P)`` and discounted state
occupancies ``rho (S,)``, everything of the linear case carries over with ``mu = rho @ phi``
replaced by ``rho`` and ``lambda`` by ``J^T``:

* the causal log-likelihood of a demonstration ``xi`` from ``s_0`` has gradient
  ``J^T (rho^xi - rho^{pi_theta, s_0})`` (for the linear reward ``J = phi`` and this is
  ``mu^xi - mu^{pi, s_0}``), so the sequential learner (:class:`NeuralMCEIRL`) steps
  ``theta <- theta - eta J^T (rho^{pi_theta, s_0} - rho^xi)``: one VJP per step, all runs at once;
* objective (6) of the assistive teacher becomes, with ``g_xi = J^T (rho^{pi_t, s} - rho^xi)``,
  ``eta^2 ||g_xi||^2 - 2 eta <theta_t - theta*, g_xi>`` = ``||theta_{t+1} - theta*||^2 -
  ||theta_t - theta*||^2``. :func:`score_pool_neural` scores a whole pool without one gradient
  per candidate: ``<theta_t - theta*, g_xi> = <J (theta_t - theta*), rho diff>`` (one JVP) and
  ``||g_xi||^2 = (rho diff)^T (J J^T) (rho diff)`` (the ``(S, S)`` Gram matrix of ``J``).

The target ``theta*`` is a batch MCE-IRL fit to the expert (:func:`make_neural_target`). It is
not identifiable: every ``theta`` whose reward differs from ``R_{theta*}`` by a policy-invariant
reward (:func:`shaping_free_projector`; a constant shift when all trajectories have the same
length) explains the expert equally well, and so does every ``theta`` with the same reward
(directions ``J`` maps to 0, symmetries of the network); the learner's step lies in the row space
of ``J``. So ``||theta_t - theta*||`` (``lambda_dist``) need not reach 0, and the experiment also
measures convergence in reward space: ``||R_{theta_t} - R_{theta*}||`` over states
(``reward_dist``), the same with the policy-invariant directions removed (``reward_dist_id``,
0 exactly when the learner's policy is ``pi*``), and in behaviour (``value_gap``, ``mu_dist_T*``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch

from .demonstrations import Demonstrations, sample_trajectories
from .evaluation import DENSE_LIMIT, occupancy_from, solve_forward
from .learners import (
    SCHEDULES,
    PolicyStats,
    batch_mce_irl,
    batch_mce_irl_lbfgs,
    learning_rate,
    policy_stats,
    project_ball,
)
from .mdp import TabularMDP, Tensor
from .planning import soft_value_iteration, value_iteration
from .rewards import FunctionalReward, make_reward_model
from .targets import EXPERTS, TeachingTarget
from .teachers import (
    AgnosticTeacher,
    AssistiveTeacher,
    BlackboxTeacher,
    Choice,
    Teacher,
    TeachingContext,
    TEACHERS,
)

OPTIMIZERS = ("sgd", "adam")
FIT_OPTIMIZERS = ("lbfgs", "adam", "sgd")
NEURAL_TEACHERS = ("agnostic", "assistive", "blackbox")


# ------------------------------------------------------------------------------- occupancies


def demo_occupancies(mdp: TabularMDP, demos: Demonstrations) -> Tensor:
    """``rho^xi(s) = sum_{tau < L} gamma^tau 1[s_tau = s]`` for each trajectory (terminals count 0).

    ``rho^xi @ phi`` is :func:`~torch_aitl.demonstrations.discounted_feature_counts`' ``mu^xi``.

    Returns:
        ``(N, S)``.
    """
    N, H = demos.actions.shape
    disc = mdp.gamma ** torch.arange(H, dtype=mdp.dtype, device=mdp.device)
    s = demos.states[:, :-1].clamp_min(0)
    w = disc * demos.mask.to(mdp.dtype)  # (N, H)
    rho = torch.zeros(N, mdp.num_states, dtype=mdp.dtype, device=mdp.device).scatter_add_(1, s, w)
    return rho * mdp.nonterminal


def start_occupancies(mdp: TabularMDP, policy: Tensor, starts: Tensor) -> Tensor:
    """``rho^{pi, s}`` for each start state: ``policy (..., S, A)``, ``starts (K,)`` -> ``(..., K, S)``."""
    onehot = torch.nn.functional.one_hot(starts, mdp.num_states).to(mdp.dtype)  # (K, S)
    return occupancy_from(mdp, policy.unsqueeze(-3), onehot)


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


# ---------------------------------------------------------------------------------- learner


class NeuralMCEIRL:
    """Sequential MCE-IRL for a reward module, ``R`` runs batched: ``theta (R, P)``.

    Each step ``theta <- theta - eta_t J^T (rho^{pi_t, s_{t,0}} - rho^{xi_t})`` (``optimizer="sgd"``,
    Algorithm 2 with ``mu`` replaced by ``rho`` and an optional ball projection), or Adam on the
    same gradient (``optimizer="adam"``; the teacher's objective (6) then no longer describes
    the learner's step exactly).

    Args:
        mdp: the MDP.
        reward_fn: the reward module as a :class:`~torch_aitl.rewards.FunctionalReward`.
        theta1: ``(R, P)`` initial parameters.
        eta: learning rate (or the schedule's scale); schedule: one of ``learners.SCHEDULES``.
        optimizer: ``"sgd"`` or ``"adam"``; betas, eps: Adam's constants.
        radius: project ``theta`` onto the ball of this radius after each step (``inf``: none).
        eval_reward: ``(S,)`` reward under which to report the policy's value.

    The interface is :class:`~torch_aitl.learners.SequentialMCEIRL`'s (``params``, ``stats``,
    ``eta_t``, ``step``, ``output_policy``, ``state_dict``), so experiments and teachers take
    either.
    """

    def __init__(self, mdp: TabularMDP, reward_fn: FunctionalReward, theta1: Tensor, *, eta: float,
                 schedule: str = "constant", optimizer: str = "sgd", betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, radius: float = float("inf"), eval_reward: Tensor | None = None) -> None:
        if eta <= 0:
            raise ValueError(f"reward.eta: expected a positive learning rate, got {eta}")
        if schedule not in SCHEDULES:
            raise ValueError(f"learner.schedule: unknown {schedule!r}; expected one of {SCHEDULES}")
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"reward.optimizer: unknown {optimizer!r}; expected one of {OPTIMIZERS}")
        if theta1.dim() != 2 or theta1.shape[1] != reward_fn.num_params:
            raise ValueError(f"theta1: expected (R, P) with P = {reward_fn.num_params}, got {tuple(theta1.shape)}")
        self.mdp, self.reward_fn = mdp, reward_fn
        self.eta, self.schedule, self.optimizer = float(eta), schedule, optimizer
        self.betas, self.eps, self.radius = (float(betas[0]), float(betas[1])), float(eps), float(radius)
        self.eval_reward = eval_reward
        self.theta = project_ball(theta1.to(mdp.dtype).detach().clone(), self.radius)
        self.theta_sum = torch.zeros_like(self.theta)
        self.m = torch.zeros_like(self.theta)
        self.v = torch.zeros_like(self.theta)
        self.t = 1
        self.refresh()
        self.reward_sum = torch.zeros_like(self.current_reward)

    def refresh(self) -> None:
        """Recompute the current reward and its policy statistics from ``theta``."""
        self.current_reward = self.reward_fn(self.theta).detach()
        self.stats: PolicyStats = policy_stats(self.mdp, self.current_reward, self.eval_reward)

    @property
    def params(self) -> Tensor:
        """``(R, P)``: the parameters the teacher sees (``theta_t``)."""
        return self.theta

    def reward(self, theta: Tensor | None = None) -> Tensor:
        """``(R, S)`` rewards of ``theta`` (default the current one)."""
        return self.current_reward if theta is None else self.reward_fn(theta).detach()

    def eta_t(self) -> float:
        return learning_rate(self.schedule, self.eta, self.t)

    def occupancy(self, starts: Tensor) -> Tensor:
        """``(R, S)``: ``rho^{pi_t, s_r}`` of each run's start state ``starts (R,)``."""
        onehot = torch.nn.functional.one_hot(starts, self.mdp.num_states).to(self.mdp.dtype)
        return occupancy_from(self.mdp, self.stats.policy, onehot)

    def gradient(self, starts: Tensor, rho_xi: Tensor) -> Tensor:
        """``(R, P)``: ``J^T (rho^{pi_t, s_{t,0}} - rho^{xi_t})``, one VJP for all runs (minus the
        causal log-likelihood's gradient)."""
        return self.reward_fn.vjp(self.theta, self.occupancy(starts) - rho_xi)

    def step(self, starts: Tensor, mu_xi: Tensor | None = None, *, rho_xi: Tensor | None = None) -> None:
        """One update of every run. Args: ``starts (R,)``, ``rho_xi (R, S)`` (``mu_xi`` is not used:
        a nonlinear reward needs the demonstration's state occupancy, not only its features)."""
        if rho_xi is None:
            raise ValueError("neural learner: step needs the demonstrations' occupancies rho_xi (R, S)")
        g = self.gradient(starts, rho_xi)
        eta = self.eta_t()
        if self.optimizer == "sgd":
            self.theta = project_ball(self.theta - eta * g, self.radius)
        else:
            b1, b2 = self.betas
            self.m = b1 * self.m + (1 - b1) * g
            self.v = b2 * self.v + (1 - b2) * g * g
            m_hat = self.m / (1 - b1**self.t)
            v_hat = self.v / (1 - b2**self.t)
            self.theta = project_ball(self.theta - eta * m_hat / (v_hat.sqrt() + self.eps), self.radius)
        self.theta_sum = self.theta_sum + self.theta
        self.t += 1
        self.refresh()
        self.reward_sum = self.reward_sum + self.current_reward

    def averaged_params(self) -> Tensor:
        """``mean_t theta_{t+1}`` (``theta_1`` before any step)."""
        return self.theta_sum / (self.t - 1) if self.t > 1 else self.theta.clone()

    def averaged_reward(self) -> Tensor:
        """``(R, S)``: ``mean_t R_{theta_{t+1}}``, Algorithm 3's average taken in reward space (for a
        linear reward the reward of ``lambda_avg``; averaging a network's weights is not meaningful)."""
        return self.reward_sum / (self.t - 1) if self.t > 1 else self.current_reward.clone()

    def output_policy(self, averaged: bool) -> Tensor:
        """``(R, S, A)``: the soft-optimal policy of the averaged reward if ``averaged``, else ``pi_{T+1}``."""
        if not averaged:
            return self.stats.policy
        return soft_value_iteration(self.mdp, self.averaged_reward()).policy.detach()

    def state_dict(self) -> dict:
        return {"theta": self.theta.clone(), "theta_sum": self.theta_sum.clone(), "reward_sum": self.reward_sum.clone(),
                "m": self.m.clone(), "v": self.v.clone(), "t": self.t}

    def load_state_dict(self, state: dict) -> None:
        dt = self.mdp.dtype
        self.theta = state["theta"].to(dt)
        self.theta_sum, self.reward_sum = state["theta_sum"].to(dt), state["reward_sum"].to(dt)
        self.m, self.v = state["m"].to(dt), state["v"].to(dt)
        self.t = int(state["t"])
        self.refresh()


def dual_objective(mdp: TabularMDP, reward: Tensor, rho_target: Tensor, start: Tensor) -> Tensor:
    """``<R, rho_target> - <start, V_soft^R>``: the causal log-likelihood up to a constant, per run.

    For demonstrations with occupancy ``rho_target`` from ``start`` the log-likelihood telescopes
    to this (exactly for deterministic transitions, in expectation otherwise; NOTES.md, note 6),
    and its gradient in ``R`` is ``rho_target - rho^{pi_R, start}``.

    Args: ``reward (..., S)``, ``rho_target (..., S)``, ``start (S,)``. Returns ``(...)``.
    """
    V = soft_value_iteration(mdp, reward).V
    return (reward * rho_target).sum(-1) - V @ start


def batch_fit(mdp: TabularMDP, reward_fn: FunctionalReward, theta0: Tensor, rho_target: Tensor, start: Tensor, *,
              lr: float = 1.0, iters: int = 200, optimizer: str = "lbfgs", tol: float = 1e-9) -> Tensor:
    """Batch MCE-IRL for a reward module: maximise the causal log-likelihood of the target occupancy.

    The gradient is ``J^T (rho_target - rho^{pi_theta, start})``: ``rho_target`` is the
    demonstrations' mean occupancy (or the expert's exact occupancy from ``start``).

    Args:
        theta0: ``(P,)`` or ``(R, P)`` initial parameters.
        rho_target: ``(S,)`` or ``(R, S)`` target occupancy.
        start: ``(S,)`` start distribution of the demonstrations.
        optimizer: ``"lbfgs"`` (to convergence: ``iters`` iterations at most, strong-Wolfe line
            search, step ``lr``; one fit per run, at set-up), or ``"adam"`` / ``"sgd"``
            (``iters`` full-batch steps of size ``lr``, all runs at once).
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
        fitted = []
        for th, rho in zip(theta, target):  # set-up only: L-BFGS's line search couples whatever it is given
            th = th.clone().requires_grad_()
            opt = torch.optim.LBFGS([th], lr=lr, max_iter=iters, tolerance_grad=tol, tolerance_change=1e-15,
                                    history_size=20, line_search_fn="strong_wolfe")

            def closure(th=th, rho=rho, opt=opt):
                opt.zero_grad()
                loss = -dual_objective(mdp, reward_fn(th), rho, start)
                loss.backward()
                return loss

            opt.step(closure)
            fitted.append(th.detach())
        theta = torch.stack(fitted)
        return theta[0] if single else theta
    m, v = torch.zeros_like(theta), torch.zeros_like(theta)
    for k in range(1, iters + 1):
        policy = soft_value_iteration(mdp, reward_fn(theta).detach()).policy.detach()
        rho_pi = occupancy_from(mdp, policy, start.expand_as(target))
        g = reward_fn.vjp(theta, rho_pi - target)  # minus the log-likelihood's gradient
        if tol > 0 and bool((g.norm(dim=-1) < tol).all()):
            break
        if optimizer == "sgd":
            theta = theta - lr * g
        else:
            m = 0.9 * m + 0.1 * g
            v = 0.999 * v + 0.001 * g * g
            theta = theta - lr * (m / (1 - 0.9**k)) / ((v / (1 - 0.999**k)).sqrt() + 1e-8)
    return theta[0] if single else theta


# ----------------------------------------------------------------------------------- targets


def expert_policy_for(mdp: TabularMDP, true_reward: Tensor, kind: str = "soft", scale: float = 10.0) -> Tensor:
    """``(S, A)``: the soft-optimal policy of ``scale * true_reward`` (``"soft"``) or the hard-optimal
    policy of ``true_reward`` (``"optimal"``); for a linear true reward, :func:`~torch_aitl.targets.make_target`'s."""
    if kind not in EXPERTS:
        raise ValueError(f"expert.kind: unknown {kind!r}; expected one of {EXPERTS}")
    if kind == "soft":
        return soft_value_iteration(mdp, scale * true_reward).policy.detach()
    return value_iteration(mdp, true_reward).policy


def _expert_parts(mdp: TabularMDP, expert_policy: Tensor, true_reward: Tensor) -> tuple[Tensor, Tensor]:
    rhs = torch.cat([mdp.features_masked, (true_reward * mdp.nonterminal).unsqueeze(-1)], dim=-1)
    sol = solve_forward(mdp, expert_policy, rhs)
    return sol[:, :-1], sol[:, -1]


def linear_target_for_expert(mdp: TabularMDP, expert_policy: Tensor, true_reward: Tensor, *,
                             radius: float = float("inf"), max_iter: int = 500, fit_lr: float | None = None,
                             fit_iters: int = 3000) -> TeachingTarget:
    """The linear learner's target for any expert (e.g. one whose reward is not linear in ``phi``).

    ``lambda*`` is the batch MCE-IRL fit from 0 to the expert's exact feature expectations over
    ``P0``: the best linear explanation of the expert, reachable from the learner's
    initialisation. By default L-BFGS to convergence (``max_iter``); with ``fit_lr`` projected
    gradient ascent inside Omega for ``fit_iters`` steps, as ``expert="optimal"`` of
    :func:`~torch_aitl.targets.make_target` (a deterministic expert has no finite optimum).

    Raises:
        ValueError: ``lambda*`` lies outside Omega (``radius``).
    """
    starts = torch.nonzero(mdp.initial > 0).squeeze(-1)
    mu_e, v_e = _expert_parts(mdp, expert_policy, true_reward)
    if fit_lr is None:
        lam_star = batch_mce_irl_lbfgs(mdp, mu_e[starts], starts, weights=mdp.initial[starts], max_iter=max_iter)
    else:
        lam_star = batch_mce_irl(mdp, mu_e[starts], starts, weights=mdp.initial[starts], lr=fit_lr, iters=fit_iters,
                                 radius=radius)
    if lam_star.norm() > radius * (1 + 1e-9):
        raise ValueError(
            f"learner.radius: lambda* has norm {lam_star.norm():.4g} > radius {radius}; Omega must contain lambda*"
        )
    star = policy_stats(mdp, (lam_star @ mdp.features_masked.T).unsqueeze(0))
    return TeachingTarget(lam_star=lam_star, expert_policy=expert_policy, mu_expert=mu_e, pi_star=star.policy[0],
                          mu_star=star.mu[0], true_reward=true_reward, expert_value=v_e, lam_true=None,
                          projector=torch.eye(mdp.num_features, dtype=mdp.dtype, device=mdp.device))


@dataclass
class NeuralTarget(TeachingTarget):
    """:class:`~torch_aitl.targets.TeachingTarget` for a reward module; ``lam_star`` is ``theta* (P,)``.

    Extra attributes:
        reward_star: ``(S,)`` ``R_{theta*}``, the target in reward space.
        rho_expert: ``(K, S)`` the expert's exact occupancy ``rho^{pi^E, s}`` from each start state.
        reward_projector: ``(S, S)`` :func:`shaping_free_projector` (``None`` for large MDPs).
    """

    reward_star: Tensor | None = None
    rho_expert: Tensor | None = None
    reward_projector: Tensor | None = None


def make_neural_target(mdp: TabularMDP, reward_fn: FunctionalReward, expert_policy: Tensor, true_reward: Tensor,
                       theta_init: Tensor, *, lr: float = 1.0, iters: int = 200, optimizer: str = "lbfgs") -> NeuralTarget:
    """``theta*``: batch MCE-IRL from ``theta_init (P,)`` to the expert's exact occupancy over ``P0``.

    Start from the learner's own initialisation so that ``theta*`` is an optimum the learner can
    reach (the analogue of ``lambda*`` of NOTES.md, note 1); see the module docstring on what is
    not identifiable. ``projector`` and ``lam_true`` are ``None``.
    """
    starts = torch.nonzero(mdp.initial > 0).squeeze(-1)
    rho_e = start_occupancies(mdp, expert_policy, starts)  # (K, S)
    theta_star = batch_fit(mdp, reward_fn, theta_init, mdp.initial[starts] @ rho_e, mdp.initial, lr=lr, iters=iters,
                           optimizer=optimizer)
    r_star = reward_fn(theta_star).detach()
    star = policy_stats(mdp, r_star.unsqueeze(0))
    mu_e, v_e = _expert_parts(mdp, expert_policy, true_reward)
    return NeuralTarget(lam_star=theta_star, expert_policy=expert_policy, mu_expert=mu_e, pi_star=star.policy[0],
                        mu_star=star.mu[0], true_reward=true_reward, expert_value=v_e, lam_true=None, projector=None,
                        reward_star=r_star, rho_expert=rho_e,
                        reward_projector=shaping_free_projector(mdp) if mdp.num_states <= DENSE_LIMIT else None)


def pretrain(mdp: TabularMDP, reward_fn: FunctionalReward, expert_policy: Tensor, start_states: Tensor, init_tasks,
             *, runs: int, horizon: int, lr: float = 1.0, iters: int = 200, optimizer: str = "lbfgs", demos_per_task: int = 0,
             streams=None) -> Tensor:
    """``theta_1 (R, P)``: batch fit from ``reward_fn.theta0`` on the start states of ``init_tasks``.

    As :func:`~torch_aitl.experiment.initial_parameters`: ``demos_per_task = 0`` fits the expert's
    exact occupancies there (same for every run); ``> 0`` that many sampled demonstrations per
    task, from each run's stream.
    """
    theta0 = reward_fn.theta0
    tasks = [int(k) for k in init_tasks]
    for k in tasks:
        if not 0 <= k < len(start_states):
            raise ValueError(f"init_tasks: unknown task index {k}; expected 0..{len(start_states) - 1}")
    if not tasks or iters <= 0:
        return theta0.expand(runs, -1).clone()
    starts = start_states[tasks]
    start = torch.zeros(mdp.num_states, dtype=mdp.dtype, device=mdp.device)
    start[starts] = 1.0 / len(tasks)
    if demos_per_task <= 0:
        rho = start_occupancies(mdp, expert_policy, starts).mean(0)
        theta = batch_fit(mdp, reward_fn, theta0, rho, start, lr=lr, iters=iters, optimizer=optimizer)
        return theta.expand(runs, -1).clone()
    if streams is None:
        raise ValueError("pretrain: sampled pre-training needs run streams")
    u = streams.uniform(len(tasks) * demos_per_task, horizon, 2)  # (R, K*N, H, 2)
    rep = starts.repeat_interleave(demos_per_task).repeat(runs)
    demos = sample_trajectories(mdp, expert_policy, rep, horizon=horizon, uniforms=u.reshape(-1, horizon, 2))
    rho = demo_occupancies(mdp, demos).reshape(runs, len(tasks) * demos_per_task, -1).mean(1)
    return batch_fit(mdp, reward_fn, theta0.expand(runs, -1), rho, start, lr=lr, iters=iters, optimizer=optimizer)


# ---------------------------------------------------------------------------------- teacher


def score_pool_neural(rho_pi: Tensor, rho_pool: Tensor, j_gap: Tensor, gram: Tensor, eta: float
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """Objective (6) for a reward module, every candidate of every run, one tensor evaluation.

    With ``diff = rho^{pi_t, s_k} - rho^{xi_km}`` and ``g = J^T diff``:
    ``eta^2 ||g||^2 - 2 eta <theta_t - theta*, g>`` = ``eta^2 diff^T G diff - 2 eta diff . (J gap)``.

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

    The pool is :class:`~torch_aitl.teachers.AssistiveTeacher`'s (the same draws), with each
    candidate's occupancy ``rho^xi`` (``rho_pool (R, K, M, S)``). Per step: one occupancy solve
    for the learner's ``rho^{pi_t, s}`` at the ``K`` start states, one JVP, one Gram matrix.

    Extras: ``objective``; ``beta`` and ``delta``, the eq.-(7) diagnostics in parameter space
    (``g^syn = beta (theta_t - theta*)``, ``delta = ||g_xi - g^syn||``).
    """

    def __init__(self, ctx: TeachingContext, demos_per_start: int = 5, include_expected: bool = False) -> None:
        if ctx.occupancy is None:
            raise ValueError("neural assistive teacher: the teaching context must give demonstrations' occupancies")
        super().__init__(ctx, demos_per_start=demos_per_start, include_expected=include_expected)

    def choose(self, learner, t):
        K = self.ctx.start_states
        eta = learner.eta_t()
        theta = learner.params
        gap = theta - self.ctx.target.lam_star  # (R, P)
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


def make_neural_teacher(name: str, ctx: TeachingContext, **options) -> Teacher:
    """A teacher for a neural learner: ``agnostic``, ``assistive`` (:class:`NeuralAssistiveTeacher`) or
    ``blackbox``. The synthetic teacher gives a feature vector, not a demonstration: it has no
    occupancy, so it teaches linear rewards only."""
    if name == "synthetic":
        raise ValueError("teacher.name: the synthetic teacher gives mu^syn, which has no state occupancy: "
                         "it teaches linear rewards only (reward=linear)")
    classes = {"agnostic": AgnosticTeacher, "assistive": NeuralAssistiveTeacher, "blackbox": BlackboxTeacher}
    if name not in classes:
        raise ValueError(f"teacher.name: unknown teacher {name!r}; expected one of {TEACHERS}")
    if ctx.occupancy is None:
        raise ValueError("neural teachers need a teaching context with occupancy=demo_occupancies")
    try:
        return classes[name](ctx, **options)
    except TypeError as err:
        raise ValueError(f"teacher ({name}): bad options {sorted(options)}: {err}") from err


# ------------------------------------------------------------------------------ from a config


def _fit_options(rcfg: Mapping) -> dict[str, Any]:
    fcfg = dict(rcfg.get("fit", {}) or {})
    return {"lr": float(fcfg.get("lr", 1.0)), "iters": int(fcfg.get("iters", 200)),
            "optimizer": str(fcfg.get("optimizer", "lbfgs"))}


def build_neural_learner(rcfg: Mapping, mdp: TabularMDP, expert_policy: Tensor, true_reward: Tensor,
                         start_states: Tensor, init_tasks, *, runs: int, horizon: int, schedule: str = "constant",
                         demos_per_task: int = 0, streams=None) -> tuple[NeuralTarget, NeuralMCEIRL]:
    """The reward module, pre-trained learner and target of a ``reward`` config (``conf/reward/mlp.yaml``).

    ``theta_0`` is the module's seeded initialisation (``reward.init_seed``, shared by all runs),
    ``theta_1`` the batch fit from it on ``init_tasks``, and ``theta*`` the batch fit from
    ``theta_1`` on every start state (from ``theta_0`` when pre-training is per run), so the
    learner can reach it.
    """
    if "model" not in rcfg:
        raise ValueError("reward.model: required for a non-linear reward, e.g. {_target_: torch_aitl.rewards.MLPReward}")
    module = make_reward_model(rcfg["model"], mdp.num_features, seed=int(rcfg.get("init_seed", 0)), dtype=mdp.dtype,
                               device=mdp.device)
    fn = FunctionalReward(module, mdp)
    fit = _fit_options(rcfg)
    theta1 = pretrain(mdp, fn, expert_policy, start_states, init_tasks, runs=runs, horizon=horizon,
                      demos_per_task=demos_per_task, streams=streams, **fit)
    shared = bool((theta1 == theta1[:1]).all())
    target = make_neural_target(mdp, fn, expert_policy, true_reward, theta1[0] if shared else fn.theta0, **fit)
    radius = rcfg.get("radius")
    learner = NeuralMCEIRL(
        mdp, fn, theta1, eta=float(rcfg.get("eta", 0.05)), schedule=schedule, optimizer=str(rcfg.get("optimizer", "sgd")),
        radius=float("inf") if radius is None else float(radius), eval_reward=true_reward,
    )
    return target, learner
