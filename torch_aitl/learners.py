"""MCE-IRL learners with a linear reward ``R(s) = <lambda, phi(s)>``, batched over runs.

* :func:`batch_mce_irl`: gradient ascent on the causal log-likelihood (paper eq. 1 and 3),
  ``lambda <- Proj_Omega[lambda + eta (mu^Xi - mu^{pi_lambda})]``, used to pre-train a learner's
  initial skills on a subset of tasks and to fit the teacher's target ``lambda*``.
* :class:`SequentialMCEIRL`: Algorithm 2, the online projected-gradient learner
  ``lambda_{t+1} = Proj_Omega[lambda_t - eta_t (mu^{pi_t, s_{t,0}} - mu^{xi_t})]``, holding
  ``R`` independent runs as one ``(R, d)`` parameter tensor.

Omega is the L2 ball of radius ``r``; :func:`project_ball` is the projection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .evaluation import solve_forward
from .fused import soft_evaluate
from .fused import supports as supports_fused
from .mdp import TabularMDP, Tensor
from .planning import soft_value_iteration

SCHEDULES = ("constant", "inv_sqrt", "inv_t")


def project_ball(lam: Tensor, radius: float) -> Tensor:
    """Project each row of ``lam (..., d)`` onto ``{||x||_2 <= radius}``."""
    norm = lam.norm(dim=-1, keepdim=True)
    return lam * torch.clamp(radius / norm.clamp_min(1e-300), max=1.0)


def learning_rate(schedule: str, eta: float, t: int) -> float:
    """``eta_t`` at step ``t >= 1``: ``constant`` ``eta``, ``inv_sqrt`` ``eta / sqrt(t)``, ``inv_t`` ``eta / t``."""
    if schedule == "constant":
        return eta
    if schedule == "inv_sqrt":
        return eta / math.sqrt(t)
    if schedule == "inv_t":
        return eta / t
    raise ValueError(f"learner.schedule: unknown {schedule!r}; expected one of {SCHEDULES}")


@dataclass
class PolicyStats:
    """What the learner's current policy implies, for every run at once.

    Attributes:
        policy: ``(R, S, A)`` soft-optimal policy of the current reward.
        mu: ``(R, S, d)`` feature expectations ``mu^{pi_t, s}`` from every state.
        value: ``(R, S)`` plain value of the policy under the evaluation reward (if given).
    """

    policy: Tensor
    mu: Tensor
    value: Tensor | None


def policy_stats(mdp: TabularMDP, reward: Tensor, eval_reward: Tensor | None = None) -> PolicyStats:
    """Soft VI on ``reward (R, S)``, then ``mu`` (and the value under ``eval_reward (S,)``) in one solve.

    On a sparse MDP of bounded depth (the car world) both run as one fused pass
    (:func:`torch_aitl.fused.soft_evaluate`); otherwise ``soft_value_iteration`` then ``solve_forward``.
    The results are constants either way (no autograd graph).
    """
    rhs = mdp.features_masked
    if eval_reward is not None:
        rhs = torch.cat([rhs, (eval_reward * mdp.nonterminal).unsqueeze(-1).to(rhs.dtype)], dim=-1).detach()
    if supports_fused(mdp) and isinstance(reward, Tensor) and reward.dtype == mdp.dtype and reward.device == mdp.device:
        policy, sol = soft_evaluate(mdp, reward.detach(), rhs)
    else:
        policy = soft_value_iteration(mdp, reward).policy.detach()
        sol = solve_forward(mdp, policy, rhs)  # (R, S, d [+1])
    d = mdp.num_features
    return PolicyStats(policy, sol[..., :d], sol[..., d] if eval_reward is not None else None)


def batch_mce_irl(
    mdp: TabularMDP,
    mu_demo: Tensor,
    starts: Tensor,
    *,
    weights: Tensor | None = None,
    lam0: Tensor | None = None,
    lr: float = 0.5,
    iters: int = 500,
    radius: float = float("inf"),
    tol: float = 0.0,
) -> Tensor:
    """Batch MCE-IRL by projected gradient ascent on the causal log-likelihood.

    The gradient of the (weighted) log-likelihood is ``sum_k w_k (mu_demo_k - mu^{pi_lambda, s_k})``.

    Args:
        mu_demo: ``(K, d)`` or ``(R, K, d)`` demonstrations' (mean) feature counts per start.
        starts: ``(K,)`` start state of each row of ``mu_demo``.
        weights: ``(K,)`` weights summing to 1 (default uniform).
        lam0: ``(d,)`` or ``(R, d)`` initial parameters (default 0).
        lr: step size; iters: number of steps; radius: Omega's radius.
        tol: stop early once every run's gradient norm is below ``tol``.

    Returns:
        ``(d,)`` or ``(R, d)`` fitted parameters.
    """
    starts = torch.as_tensor(starts, device=mdp.device).long()
    K, d = starts.shape[0], mdp.num_features
    if mu_demo.shape[-2:] != (K, d):
        raise ValueError(f"mu_demo: expected (..., K, d) = (..., {K}, {d}), got {tuple(mu_demo.shape)}")
    w = torch.full((K,), 1.0 / K, dtype=mdp.dtype, device=mdp.device) if weights is None else weights
    lam = torch.zeros(mu_demo.shape[:-2] + (d,), dtype=mdp.dtype, device=mdp.device) if lam0 is None else lam0.clone()
    target = (w[:, None] * mu_demo).sum(-2)
    for _ in range(iters):
        stats = policy_stats(mdp, lam @ mdp.features_masked.T)
        grad = target - (w[:, None] * stats.mu[..., starts, :]).sum(-2)
        lam = project_ball(lam + lr * grad, radius)
        if tol > 0 and bool((grad.norm(dim=-1) < tol).all()):
            break
    return lam


class SequentialMCEIRL:
    """Algorithm 2 for ``R`` runs at once: online projected gradient on ``lambda (R, d)``.

    Args:
        mdp: the MDP (the learner knows ``M \\ R``).
        lam1: ``(R, d)`` initial parameters ``lambda_1``.
        eta: learning rate (or the schedule's scale); schedule: one of :data:`SCHEDULES`.
        radius: Omega's radius ``r``.
        eval_reward: ``(S,)`` optional reward under which to report the policy's value.
    """

    def __init__(self, mdp: TabularMDP, lam1: Tensor, *, eta: float, schedule: str = "constant",
                 radius: float = float("inf"), eval_reward: Tensor | None = None) -> None:
        if eta <= 0:
            raise ValueError(f"learner.eta: expected a positive learning rate, got {eta}")
        if schedule not in SCHEDULES:
            raise ValueError(f"learner.schedule: unknown {schedule!r}; expected one of {SCHEDULES}")
        self.mdp, self.eta, self.schedule, self.radius = mdp, float(eta), schedule, float(radius)
        self.eval_reward = eval_reward
        self.lam = project_ball(lam1.to(mdp.dtype), self.radius)
        self.lam_sum = torch.zeros_like(self.lam)
        self.t = 1
        self.stats = policy_stats(mdp, self.reward(), eval_reward)

    @property
    def params(self) -> Tensor:
        """``(R, d)``: the parameters the teacher sees (``lambda_t``)."""
        return self.lam

    def reward(self, lam: Tensor | None = None) -> Tensor:
        """``(R, S)`` reward of ``lambda`` (default the current one)."""
        return (self.lam if lam is None else lam) @ self.mdp.features_masked.T

    def eta_t(self) -> float:
        return learning_rate(self.schedule, self.eta, self.t)

    def gradient(self, starts: Tensor, mu_xi: Tensor) -> Tensor:
        """``(R, d)``: ``mu^{pi_t, s_{t,0}} - mu^{xi_t}`` for each run's demonstration."""
        rows = torch.arange(self.lam.shape[0], device=self.lam.device)
        return self.stats.mu[rows, starts] - mu_xi

    def step(self, starts: Tensor, mu_xi: Tensor) -> None:
        """One update of every run. Args: ``starts (R,)`` state indices, ``mu_xi (R, d)``."""
        self.update(starts, mu_xi)
        self.refresh()

    def update(self, starts: Tensor, mu_xi: Tensor) -> None:
        """:meth:`step`'s parameter update alone; :attr:`stats` stay stale until :meth:`refresh`
        (or :func:`refresh_together`, which batches the refresh of several learners)."""
        self.lam = project_ball(self.lam - self.eta_t() * self.gradient(starts, mu_xi), self.radius)
        self.lam_sum = self.lam_sum + self.lam
        self.t += 1

    def refresh(self) -> None:
        """Recompute :attr:`stats` for the current parameters."""
        self.stats = policy_stats(self.mdp, self.reward(), self.eval_reward)

    def averaged_params(self) -> Tensor:
        """``lambda_avg = mean_t lambda_{t+1}`` (Algorithm 3's output; ``lambda_1`` before any step)."""
        return self.lam_sum / (self.t - 1) if self.t > 1 else self.lam.clone()

    def output_policy(self, averaged: bool) -> Tensor:
        """``(R, S, A)``: ``pi^{lambda_avg}`` (Algorithm 3) if ``averaged`` else ``pi_{T+1}`` (Algorithm 4)."""
        if not averaged:
            return self.stats.policy
        return soft_value_iteration(self.mdp, self.reward(self.averaged_params())).policy.detach()

    def state_dict(self) -> dict:
        return {"lam": self.lam.clone(), "lam_sum": self.lam_sum.clone(), "t": self.t}

    def load_state_dict(self, state: dict) -> None:
        self.lam = state["lam"].to(self.mdp.dtype)
        self.lam_sum = state["lam_sum"].to(self.mdp.dtype)
        self.t = int(state["t"])
        self.stats = policy_stats(self.mdp, self.reward(), self.eval_reward)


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
    """Indices of :class:`SequentialMCEIRL` learners that :func:`refresh_together` can batch.

    One group per (MDP, evaluation reward), compared by value; any other learner is alone.
    """
    groups: list[list[int]] = []
    for i, learner in enumerate(learners):
        for g in groups:
            first = learners[g[0]]
            if (type(learner) is SequentialMCEIRL and type(first) is SequentialMCEIRL
                    and _same_mdp(first.mdp, learner.mdp) and _same_reward(first.eval_reward, learner.eval_reward)):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def refresh_together(learners, groups: list[list[int]] | None = None) -> list[PolicyStats]:
    """:meth:`SequentialMCEIRL.refresh` for several learners, one :func:`policy_stats` per group.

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
        stats = policy_stats(first.mdp, rewards, first.eval_reward)
        lo = 0
        for i in g:
            hi = lo + learners[i].lam.shape[0]
            learners[i].stats = PolicyStats(stats.policy[lo:hi], stats.mu[lo:hi],
                                            None if stats.value is None else stats.value[lo:hi])
            lo = hi
        out.append(stats)
    return out


def mce_log_likelihood(mdp: TabularMDP, lam: Tensor, mu_demo: Tensor, starts: Tensor, weights: Tensor) -> Tensor:
    """Expected causal log-likelihood ``sum_k w_k (<lambda, mu_demo_k> - V_soft_lambda(s_k))`` (eq. 1).

    Exact for demonstrations' mean feature counts ``mu_demo (K, d)`` from starts ``(K,)``: the
    log-likelihood telescopes (NOTES.md, note 6), in expectation for stochastic transitions.
    """
    V = soft_value_iteration(mdp, lam @ mdp.features_masked.T).V
    return (weights * ((mu_demo * lam).sum(-1) - V[starts])).sum()


def batch_mce_irl_lbfgs(
    mdp: TabularMDP,
    mu_demo: Tensor,
    starts: Tensor,
    *,
    weights: Tensor | None = None,
    lam0: Tensor | None = None,
    max_iter: int = 500,
    tol: float = 1e-9,
) -> Tensor:
    """Batch MCE-IRL to convergence with L-BFGS (strong-Wolfe line search) on the log-likelihood.

    Much faster than plain gradient ascent on the ill-conditioned car world. The gradient is the
    closed form ``mu_demo - mu^{pi_lambda}`` (autograd through soft VI's implicit backward), so every
    step is a combination of gradients and stays in the identifiable subspace reachable from ``lam0``.

    Args:
        mu_demo: ``(K, d)``; starts ``(K,)``; weights ``(K,)`` (default uniform); lam0 ``(d,)`` (default 0).

    Returns:
        ``(d,)`` the maximiser reachable from ``lam0``.
    """
    starts = torch.as_tensor(starts, device=mdp.device).long()
    K, d = starts.shape[0], mdp.num_features
    if mu_demo.shape != (K, d):
        raise ValueError(f"mu_demo: expected (K, d) = ({K}, {d}), got {tuple(mu_demo.shape)}")
    w = torch.full((K,), 1.0 / K, dtype=mdp.dtype, device=mdp.device) if weights is None else weights
    lam = (torch.zeros(d, dtype=mdp.dtype, device=mdp.device) if lam0 is None else lam0.detach().clone()).requires_grad_()
    opt = torch.optim.LBFGS([lam], lr=1.0, max_iter=max_iter, tolerance_grad=tol, tolerance_change=1e-15,
                            history_size=20, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = -mce_log_likelihood(mdp, lam, mu_demo, starts, w)
        loss.backward()
        return loss

    opt.step(closure)
    return lam.detach()
