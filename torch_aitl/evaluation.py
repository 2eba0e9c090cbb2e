"""Policy evaluation: the linear systems of a fixed policy, solved exactly or iteratively.

For a policy ``pi`` let ``P_pi[s, s'] = sum_a pi(a|s) T(s'|s,a)`` with the rows of terminal
states set to zero (they absorb with value 0). Everything here is one of two linear systems:

* forward (Bellman evaluation): ``X = B + gamma P_pi X``, so ``X = (I - gamma P_pi)^{-1} B``.
  With ``B = phi`` it gives the feature expectations ``mu^{pi, s}``; with ``B = r_pi`` values.
* transposed (flow of mass): ``Y = b + gamma P_pi^T Y``: discounted occupancies from a start
  distribution, and the adjoint system of soft value iteration's implicit gradient.

Methods (``method=``; every one selectable, :func:`choose_method` says what ``"auto"`` picks):

* ``"dense"``: build ``P_pi`` ``(..., S, S)`` and call ``torch.linalg.solve``: exact, for small ``S``.
* ``"gmres"``: restarted GMRES on the sparse ``P_pi`` (:mod:`torch_aitl.linsolve`), batched over
  policies and columns, any device; stops at a relative residual ``tol``.
* ``"splu"``: scipy's sparse LU, one factorisation per policy (CPU).
* ``"iterative"`` (alias ``"neumann"``): the Neumann series with only
  :meth:`TabularMDP.expect_next` / :meth:`TabularMDP.push_forward`, stopping when a step is below
  ``tol``; on a cyclic MDP it needs ``log(tol) / log(gamma)`` sweeps (kept as the baseline).

Structure exploited: when the MDP has a bounded :attr:`~torch_aitl.mdp.TabularMDP.depth` ``D``
(every trajectory reaches a terminal state within ``D`` steps; the car world), ``P_pi^(D+1) = 0``
and the series is finite. The iterative method then runs exactly ``D`` sweeps (exact, no stopping
test, no host synchronisation), and on the sparse form each state is updated once, in order of
depth (``O(S A K)`` work in all, :mod:`torch_aitl.layers`).

:func:`finite_horizon_occupancy` is the time-indexed counterpart for the policies of
``soft_value_iteration(..., horizon=H)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .mdp import TabularMDP, Tensor, broadcast_batch

from . import layers
from .linsolve import ConvergenceError, policy_solve
from .linsolve import report as _report

__all__ = [
    "ConvergenceError", "METHODS", "choose_method", "SolverPlan", "solver_plan", "default_tol", "krylov_tol", "solve_forward", "solve_transposed",
    "feature_expectations", "policy_reward", "policy_value", "state_occupancies", "occupancy_from",
    "finite_horizon_occupancy", "finite_horizon_solve", "check_policy",
]

#: Largest dense-form MDP that ``"auto"`` solves by dense LU (and the size up to which callers
#: may build ``(S, S)`` matrices at all).
DENSE_LIMIT = 2048
#: Cyclic MDPs up to this many states are solved by dense LU under ``"auto"`` whatever their form
#: (measured, docs/solvers.md: below it one LU beats the sparse methods' set-up).
AUTO_DENSE_STATES = 256
#: On CPU, cyclic MDPs up to this many states use ``"splu"`` under ``"auto"``, larger ones
#: ``"gmres"`` (measured, docs/solvers.md: on a 10^6-state grid soft VI + mu took 226 s with
#: splu against 1137 s with GMRES; larger sizes are unmeasured, and a factorisation there
#: takes ~1 GB).
AUTO_SPLU_STATES = 1_000_000
METHODS = ("auto", "dense", "gmres", "splu", "iterative", "neumann")


def default_tol(dtype: torch.dtype) -> float:
    """Relative tolerance that a fixed-point iteration can reach in ``dtype``."""
    return 1e-12 if dtype == torch.float64 else 1e-6


def choose_method(mdp: TabularMDP, method: str = "auto") -> str:
    """The solver ``method`` stands for on ``mdp``: one of ``"dense"``, ``"gmres"``, ``"splu"``, ``"iterative"``.

    ``"auto"``: the exact layered sweeps (``"iterative"``) when the depth is bounded; on a cyclic
    MDP dense LU up to :data:`AUTO_DENSE_STATES` states (or a dense-form MDP up to
    :data:`DENSE_LIMIT`), then on CPU ``"splu"`` up to :data:`AUTO_SPLU_STATES`, else ``"gmres"``.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(map(repr, METHODS))}, got {method!r}")
    if method == "neumann":
        return "iterative"
    if method != "auto":
        return method
    if mdp.depth is not None:
        return "iterative"
    S = mdp.num_states
    if S <= AUTO_DENSE_STATES or (not mdp.is_sparse and S <= DENSE_LIMIT):
        return "dense"
    if mdp.device.type == "cpu" and S <= AUTO_SPLU_STATES:
        return "splu"
    return "gmres"


#: Memory that the factorisations kept across a learner's refreshes may take (``72 S^1.2`` bytes
#: per run for a sparse one, the fill of a 2D grid's; ``8 S^2`` for a dense one).
KEEP_BYTES = 2**30


#: The solvers whose factorisations ``reuse=True`` keeps across refreshes: dense LU (measured 3.2x
#: faster teaching at 100 states, gamma 0.9). Not SuperLU: :func:`~torch_aitl.linsolve.splu`
#: already reuses its last factorisations across solves, and keeping them per run measured no
#: faster at 900 states (docs/solvers.md, *The solver policy*); ``reuse="always"`` selects it.
KEEP_AUTO = ("dense",)


@dataclass(frozen=True)
class SolverPlan:
    """How the statistics of policies on one MDP are solved (:func:`solver_plan`).

    Attributes:
        soft: ``"layered"`` (bounded depth: exact sweeps, no stopping test) or ``"newton"`` (soft
            policy iteration, :func:`torch_aitl.planning.soft_value_iteration`).
        fused: whether soft VI and the evaluation run as one layered pass
            (:func:`torch_aitl.layers.soft_evaluate`; the car world).
        linear: the policy-evaluation solver, as :func:`choose_method` names it.
        newton_linear: the linear solver of soft policy iteration's Newton steps (never the
            Neumann series, which inside Newton would be value iteration again).
        keep: ``"dense"`` or ``"splu"``: a solver whose factorisations are kept across solves of
            nearby policies (:class:`~torch_aitl.linsolve.KeptFactors`), or ``None``.
    """

    soft: str
    fused: bool
    linear: str
    newton_linear: str
    keep: str | None


def solver_plan(mdp: TabularMDP, *, method: str = "auto", batch: int = 1, state_reward: bool = True,
                reuse: bool | str = True) -> SolverPlan:
    """The one place that decides how policies' statistics are solved on ``mdp``, from its structure
    (depth, form, size), the device, the batch of ``batch`` policies and the reward's form
    (measurements: docs/solvers.md, *The solver policy*).

    * bounded depth: layered sweeps, fused with the evaluation for a state reward on a layered
      sparse MDP;
    * cycles: soft policy iteration; the linear solver by :func:`choose_method` (``method``);
      factorisations kept across refreshes (:class:`~torch_aitl.linsolve.KeptFactors`: a
      warm-started Newton iteration's steps then cost triangular solves) when ``reuse`` is
      ``True`` and the solver is one of :data:`KEEP_AUTO`, or ``reuse="always"`` and it factorises
      (``"dense"`` or ``"splu"``), and ``batch`` of them fit in :data:`KEEP_BYTES`.
    """
    linear = choose_method(mdp, method)
    if mdp.depth is not None:
        return SolverPlan("layered", state_reward and layers.supports(mdp), linear, "gmres" if linear == "iterative"
                          else linear, None)
    S = mdp.num_states
    per_run = 8 * S * S if linear == "dense" else 72 * S ** 1.2
    factorises = linear in ("dense", "splu") and batch * per_run <= KEEP_BYTES
    keep = linear if factorises and (reuse == "always" or (reuse is True and linear in KEEP_AUTO)) else None
    return SolverPlan("newton", False, linear, "gmres" if linear == "iterative" else linear, keep)


def krylov_tol(dtype: torch.dtype) -> float:
    """Default relative residual of ``"gmres"`` (which iterates in float64 whatever ``dtype``)."""
    return 1e-12 if dtype == torch.float64 else 1e-7


def _krylov_max_iter(max_iter: int | None) -> int:
    return 20_000 if max_iter is None else int(max_iter)


def _exact_depth(mdp: TabularMDP, max_iter: int | None) -> int | None:
    """The number of sweeps that solve exactly, if the MDP's depth is bounded (and within budget)."""
    depth = mdp.depth
    if depth is None or (max_iter is not None and depth > max_iter):
        return None
    return depth


def _needs_grad(*tensors: Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


#: Sweeps of the Neumann series allowed at ``gamma = 1`` (on a proper MDP its error shrinks by the
#: spectral radius of ``P_pi``, which no bound of the discount gives).
UNDISCOUNTED_MAX_ITER = 100_000


def _max_iter(gamma: float, tol: float) -> int:
    # The Neumann series error shrinks by gamma per step; add slack for the start-up transient.
    if gamma == 0.0:
        return 2
    if gamma >= 1.0:
        return UNDISCOUNTED_MAX_ITER
    return int(math.ceil(math.log(tol) / math.log(gamma))) + 100


def _converged(new: Tensor, old: Tensor, tol: float) -> bool:
    step = (new - old).abs().amax()
    scale = new.abs().amax().clamp_min(1.0)
    return bool(step <= tol * scale)


def solve_forward(
    mdp: TabularMDP,
    policy: Tensor,
    rhs: Tensor,
    *,
    method: str = "auto",
    tol: float | None = None,
    max_iter: int | None = None,
    on_nonconvergence: str = "raise",
    guess: Tensor | None = None,
) -> Tensor:
    """Solve ``X = rhs + gamma P_pi X``.

    Args:
        policy: ``(..., S, A)``.
        rhs: ``(..., S, k)`` (broadcast against the policy's batch shape).
        method: see the module docstring and :func:`choose_method`.
        tol: relative tolerance (default :func:`default_tol`): for ``"gmres"`` on the residual
            ``||rhs - (I - gamma P_pi) X||_2 / ||rhs||_2`` of every column, for ``"iterative"``
            on the step of the series.
        max_iter: sweeps (``"iterative"``) or Krylov steps per column (``"gmres"``).
        guess: ``(..., S, k)`` initial guess for ``"gmres"`` (ignored by the other methods).

    Differentiable in ``policy`` and ``rhs`` with every method (``"gmres"`` / ``"splu"``: the
    adjoint system solved by the same method).

    Returns:
        ``(..., S, k)``.
    """
    gamma = mdp.gamma
    if gamma == 1.0:  # the system (I - P_pi) X = rhs is singular on an improper MDP
        mdp.check_proper("policy evaluation at gamma = 1")
    chosen = choose_method(mdp, method)
    if chosen in ("gmres", "splu"):
        batch = broadcast_batch(policy.shape[:-2], rhs.shape[:-2])
        S, A = policy.shape[-2:]
        k = rhs.shape[-1]
        B = math.prod(batch)
        x0 = None if guess is None else guess.expand(*batch, S, k).reshape(B, S, k)
        tol = krylov_tol(rhs.dtype) if tol is None else tol
        X = policy_solve(mdp, policy.expand(*batch, S, A).reshape(B, S, A), rhs.expand(*batch, S, k).reshape(B, S, k),
                         method=chosen, tol=tol, max_iter=_krylov_max_iter(max_iter), x0=x0,
                         on_nonconvergence=on_nonconvergence)
        return X.reshape(*batch, S, k)
    if chosen == "dense":
        P = mdp.policy_matrix(policy)  # (..., S, S)
        eye = torch.eye(mdp.num_states, dtype=P.dtype, device=P.device)
        batch = torch.broadcast_shapes(P.shape[:-2], rhs.shape[:-2])
        M = (eye - gamma * P).expand(*batch, *P.shape[-2:])
        return torch.linalg.solve(M, rhs.expand(*batch, *rhs.shape[-2:]))
    weight = policy * mdp.nonterminal[:, None]  # (..., S, A)
    depth = _exact_depth(mdp, max_iter)
    if depth is not None:
        if layers.supports(mdp) and not _needs_grad(policy, rhs):
            return layers.solve_forward(mdp, policy, rhs)
        X = rhs
        for _ in range(depth):
            X = rhs + gamma * (mdp.expect_next(X.transpose(-1, -2)) * weight.unsqueeze(-3)).sum(-1).transpose(-1, -2)
        return X.expand(*broadcast_batch(weight.shape[:-2], rhs.shape[:-2]), *rhs.shape[-2:])
    tol = default_tol(rhs.dtype) if tol is None else tol
    max_iter = _max_iter(gamma, tol) if max_iter is None else max_iter
    X = rhs
    for _ in range(max_iter):
        nxt = mdp.expect_next(X.transpose(-1, -2))  # (..., k, S, A)
        new = rhs + gamma * (nxt * weight.unsqueeze(-3)).sum(-1).transpose(-1, -2)
        if _converged(new, X, tol):
            return new
        X = new
    _report(f"policy evaluation did not converge to tol={tol} within max_iter={max_iter} iterations", on_nonconvergence)
    return X


def solve_transposed(
    mdp: TabularMDP,
    policy: Tensor,
    rhs: Tensor,
    *,
    method: str = "auto",
    tol: float | None = None,
    max_iter: int | None = None,
    on_nonconvergence: str = "raise",
) -> Tensor:
    """Solve ``Y = rhs + gamma P_pi^T Y`` (mass flowing forward under ``pi``).

    Args:
        policy: ``(..., S, A)``.
        rhs: ``(..., S)``.
        method, tol, max_iter: as for :func:`solve_forward`.

    Returns:
        ``(..., S)``.
    """
    gamma = mdp.gamma
    if gamma == 1.0:
        mdp.check_proper("occupancies at gamma = 1")
    chosen = choose_method(mdp, method)
    if chosen in ("gmres", "splu"):
        batch = broadcast_batch(policy.shape[:-2], rhs.shape[:-1])
        S, A = policy.shape[-2:]
        B = math.prod(batch)
        tol = krylov_tol(rhs.dtype) if tol is None else tol
        Y = policy_solve(mdp, policy.expand(*batch, S, A).reshape(B, S, A), rhs.expand(*batch, S).reshape(B, S, 1),
                         transposed=True, method=chosen, tol=tol, max_iter=_krylov_max_iter(max_iter),
                         on_nonconvergence=on_nonconvergence)
        return Y.reshape(*batch, S)
    if chosen == "dense":
        P = mdp.policy_matrix(policy)
        eye = torch.eye(mdp.num_states, dtype=P.dtype, device=P.device)
        batch = torch.broadcast_shapes(P.shape[:-2], rhs.shape[:-1])
        M = (eye - gamma * P).transpose(-1, -2).expand(*batch, *P.shape[-2:])
        return torch.linalg.solve(M, rhs.expand(*batch, rhs.shape[-1]).unsqueeze(-1)).squeeze(-1)
    weight = policy * mdp.nonterminal[:, None]
    depth = _exact_depth(mdp, max_iter)
    if depth is not None:
        if layers.supports(mdp) and not _needs_grad(policy, rhs):
            return layers.solve_transposed(mdp, policy, rhs)
        Y = rhs
        for _ in range(depth):
            Y = rhs + gamma * mdp.push_forward(weight * Y.unsqueeze(-1))
        return Y.expand(*broadcast_batch(weight.shape[:-2], rhs.shape[:-1]), rhs.shape[-1])
    tol = default_tol(rhs.dtype) if tol is None else tol
    max_iter = _max_iter(gamma, tol) if max_iter is None else max_iter
    Y = rhs
    for _ in range(max_iter):
        new = rhs + gamma * mdp.push_forward(weight * Y.unsqueeze(-1))
        if _converged(new, Y, tol):
            return new
        Y = new
    _report(f"occupancy solve did not converge to tol={tol} within max_iter={max_iter} iterations", on_nonconvergence)
    return Y


def check_policy(mdp: TabularMDP, policy: Tensor, horizon: int | None, name: str = "policy") -> None:
    """Raise ``ValueError`` naming ``name`` and both shapes unless ``policy`` is stationary ``(..., S, A)``
    (``horizon=None``) or time-indexed ``(..., H, S, A)`` with ``H = horizon``."""
    S, A = mdp.num_states, mdp.num_actions
    shape = tuple(policy.shape)
    if horizon is None:
        if policy.dim() < 2 or shape[-2:] != (S, A):
            raise ValueError(f"{name}: expected a stationary (..., S, A) = (..., {S}, {A}) policy, got {shape}")
        return
    if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon: expected a positive number of steps (or None for infinite), got {horizon!r}")
    if policy.dim() < 3 or shape[-3:] != (horizon, S, A):
        raise ValueError(f"{name}: with horizon={horizon} expected a time-indexed (..., H, S, A) = (..., {horizon}, {S}, "
                         f"{A}) policy, got {shape}" + (" (a stationary policy? pass horizon=None)" if shape[-2:] == (S, A)
                                                       and (policy.dim() < 3 or shape[-3] != horizon) else ""))


def finite_horizon_solve(mdp: TabularMDP, policy: Tensor, rhs: Tensor) -> Tensor:
    """``X_0`` of ``X_H = 0``, ``X_t = rhs_t + gamma P_{pi_t} X_{t+1}``: sums over the ``H`` steps of a
    time-indexed policy (terminal rows 0), from every start state.

    Args:
        policy: ``(..., H, S, A)``.
        rhs: ``(..., H, S, k)``, what each step adds (``rhs_t``), broadcast against the policy.

    Returns:
        ``(..., S, k)``. Differentiable (autograd through the ``H`` steps).
    """
    weight = policy * mdp.nonterminal[:, None]
    X = None
    for t in range(policy.shape[-3] - 1, -1, -1):
        r_t = rhs[..., t, :, :]
        if X is None:
            X = r_t
            continue
        nxt = mdp.expect_next(X.transpose(-1, -2))  # (..., k, S, A)
        X = r_t + mdp.gamma * (nxt * weight[..., t, :, :].unsqueeze(-3)).sum(-1).transpose(-1, -2)
    return X.expand(*broadcast_batch(policy.shape[:-3], rhs.shape[:-3]), *X.shape[-2:])


def feature_expectations(mdp: TabularMDP, policy: Tensor, *, method: str = "auto", tol: float | None = None,
                         horizon: int | None = None) -> Tensor:
    """Exact discounted feature expectations ``mu^{pi, s}`` for every start state at once.

    ``mu^{pi, s} = phi(s) + gamma sum_a pi(a|s) sum_s' T(s'|s,a) mu^{pi, s'}`` (terminal: 0). With
    ``horizon=H`` the sum of the first ``H`` steps, ``sum_{t<H} gamma^t E[phi(s_t) | s_0 = s]``, of a
    time-indexed policy (any ``gamma`` in ``[0, 1]``).

    Args:
        policy: ``(..., S, A)``; with ``horizon=H``, ``(..., H, S, A)`` (ValueError otherwise).

    Returns:
        ``(..., S, d)``.
    """
    check_policy(mdp, policy, horizon)
    if horizon is not None:
        phi = mdp.features_masked
        return finite_horizon_solve(mdp, policy, phi.expand(int(horizon), *phi.shape))
    return solve_forward(mdp, policy, mdp.features_masked, method=method, tol=tol)


def policy_reward(mdp: TabularMDP, policy: Tensor, reward: Tensor, *, state_action: bool = False) -> Tensor:
    """Expected one-step reward ``r_pi(s)`` of ``pi`` with terminal states masked.

    Args:
        policy: ``(..., S, A)``.
        reward: ``(..., S)``, or ``(..., S, A)`` when ``state_action``.

    Returns:
        ``(..., S)``.
    """
    r = (policy * reward).sum(-1) if state_action else reward
    return r * mdp.nonterminal


def policy_value(
    mdp: TabularMDP, policy: Tensor, reward: Tensor, *, state_action: bool = False, method: str = "auto",
    horizon: int | None = None,
) -> Tensor:
    """Plain (not soft) state values ``V^{pi, s}`` of ``pi`` under ``reward``, every start state.

    Args:
        policy: ``(..., S, A)``; with ``horizon=H``, a time-indexed ``(..., H, S, A)`` (the
            value of its ``H`` steps).
        reward: ``(..., S)`` or ``(..., S, A)`` with ``state_action=True``.

    Returns:
        ``(..., S)``.
    """
    check_policy(mdp, policy, horizon)
    if horizon is not None:
        if state_action:  # r_t(s) = sum_a pi_t(a|s) r(s, a): (..., H, S)
            r_t = policy_reward(mdp, policy, reward.unsqueeze(-3), state_action=True)
        else:
            r_t = (reward * mdp.nonterminal).unsqueeze(-2).expand(*reward.shape[:-1], int(horizon), mdp.num_states)
        return finite_horizon_solve(mdp, policy, r_t.unsqueeze(-1)).squeeze(-1)
    r = policy_reward(mdp, policy, reward, state_action=state_action)
    return solve_forward(mdp, policy, r.unsqueeze(-1), method=method).squeeze(-1)


def state_occupancies(mdp: TabularMDP, policy: Tensor) -> Tensor:
    """Discounted state occupancies ``rho^{pi, s}(s') = sum_tau gamma^tau P(s_tau = s' | s_0 = s)``.

    Terminal states get occupancy 0 (they carry no reward), so ``V^{pi, s} = rho^{pi, s} @ r`` and
    ``mu^{pi, s} = rho^{pi, s} @ phi``. Dense: ``(..., S, S)`` memory.

    Args:
        policy: ``(..., S, A)``.

    Returns:
        ``(..., S, S')``, row ``s`` the occupancy from start state ``s``.
    """
    eye = torch.eye(mdp.num_states, dtype=policy.dtype, device=policy.device)
    N = solve_forward(mdp, policy, eye * mdp.nonterminal[:, None], method="dense")
    return N * mdp.nonterminal


def occupancy_from(
    mdp: TabularMDP, policy: Tensor, start: Tensor, *, method: str = "auto", tol: float | None = None,
    horizon: int | None = None,
) -> Tensor:
    """Discounted state occupancy ``sum_s start(s) rho^{pi, s}`` from a start distribution.

    Scales to large ``S`` (no ``(S, S)`` matrix with ``method="iterative"``). With ``horizon=H``,
    the occupancy of the first ``H`` steps of a time-indexed policy, ``sum_{t<H} gamma^t D_t``
    (:func:`finite_horizon_occupancy`; terminal states 0).

    Args:
        policy: ``(..., S, A)``; with ``horizon=H``, ``(..., H, S, A)``.
        start: ``(..., S)`` start weights (a distribution, or a one-hot start state).

    Returns:
        ``(..., S)``.
    """
    check_policy(mdp, policy, horizon)
    if horizon is not None:
        D = finite_horizon_occupancy(mdp, policy, start)[..., :-1, :]  # (..., H, S)
        disc = mdp.gamma ** torch.arange(int(horizon), dtype=D.dtype, device=D.device)
        return (disc.unsqueeze(-1) * D).sum(-2) * mdp.nonterminal
    return solve_transposed(mdp, policy, start * mdp.nonterminal, method=method, tol=tol) * mdp.nonterminal


def finite_horizon_occupancy(mdp: TabularMDP, policy: Tensor, start: Tensor) -> Tensor:
    """State distributions ``D[..., t, s] = P(s_t = s)`` of a time-indexed policy, ``t = 0 .. H``.

    ``D_0 = start`` and ``D_{t+1}(s') = sum_{s,a} D_t(s) pi_t(a|s) T(s'|s,a)`` over non-terminal
    ``s``; mass in a terminal state stays there. The discounted occupancy of the first ``H``
    steps is ``sum_{t<H} gamma^t D_t`` (so ``mu = that @ phi``); imitation's
    ``mce_occupancy_measures`` also counts the state after the last action,
    ``sum_{t<=H} gamma^t D_t``.

    Args:
        policy: ``(..., H, S, A)``, e.g. ``soft_value_iteration(mdp, r, horizon=H).policy``.
        start: ``(..., S)`` start distribution.

    Returns:
        ``(..., H + 1, S)``.
    """
    if policy.dim() < 3 or policy.shape[-2:] != (mdp.num_states, mdp.num_actions):
        raise ValueError(
            f"policy: expected a time-indexed (..., H, S, A) policy with S, A = {mdp.num_states}, {mdp.num_actions}, "
            f"got {tuple(policy.shape)}"
        )
    if start.shape[-1:] != (mdp.num_states,):
        raise ValueError(f"start: expected (..., S) with S = {mdp.num_states}, got {tuple(start.shape)}")
    batch = torch.broadcast_shapes(policy.shape[:-3], start.shape[:-1])
    cur = start.expand(*batch, mdp.num_states)
    stay = mdp.terminal.to(policy.dtype)
    dists = [cur]
    for t in range(policy.shape[-3]):
        cur = mdp.push_forward(cur.unsqueeze(-1) * policy[..., t, :, :] * mdp.nonterminal[:, None]) + cur * stay
        dists.append(cur)
    return torch.stack(dists, dim=-2)


# Appended by the upper-layer redesign (issue 12): occupancies from each of a few start states.
def start_occupancies(mdp: TabularMDP, policy: Tensor, starts: Tensor) -> Tensor:
    """``rho^{pi, s}`` for each start state: ``policy (..., S, A)``, ``starts (K,)`` -> ``(..., K, S)``."""
    onehot = torch.nn.functional.one_hot(starts, mdp.num_states).to(mdp.dtype)  # (K, S)
    return occupancy_from(mdp, policy.unsqueeze(-3), onehot)
