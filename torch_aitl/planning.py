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

On an MDP of bounded :attr:`~torch_aitl.mdp.TabularMDP.depth` ``D`` (the car world: ``D = rows``)
``D`` backups from 0 are exact: they run with no stopping test, and on the sparse form each
state is backed up once, in order of depth.

On an MDP with cycles (``depth is None``) the default is soft policy iteration, which is Newton's
method on the soft Bellman equation ``F(V) = B(V) - V = 0`` with ``B(V) = logsumexp_a (r + gamma T V)``:
the Jacobian of ``B`` is ``gamma P_pi`` for the softmax policy ``pi`` of ``B``'s ``Q``, so a Newton
step solves ``(I - gamma P_pi) delta = F(V)``: it evaluates the current policy's soft value with
one linear solve (:func:`~torch_aitl.evaluation.solve_forward`). Globally convergent (each step
is a soft policy improvement) and quadratic near the fixed point. Far from it, value-iteration
sweeps run between the Newton steps while they cut the residual fast (they correct the policy
much more cheaply than the slow early Newton steps, each a factorisation); ``method="pi"`` is
plain soft policy iteration without them. The linear solves are inexact early on (relative
tolerance about the current residual, at most :data:`ETA_MAX`) and tight at the end.
``method="vi"`` keeps plain value iteration. ``horizon=H`` gives the finite-horizon, time-indexed
solution instead (imitation's ``mce_partition_fh``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from .evaluation import (
    ConvergenceError,
    _report,
    choose_method,
    default_tol,
    solver_plan,
    krylov_tol,
    solve_forward,
    solve_transposed,
)
from . import layers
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
        newton_steps: Newton steps (linear solves) of soft policy iteration; 0 for value
            iteration and the exact paths (bounded depth, ``horizon``).
        horizon: ``H`` for the time-indexed solution of ``horizon=H`` (then ``V`` is
            ``(..., H, S)`` and the others ``(..., H, S, A)``), ``None`` for the stationary one.
        factorisations: with kept ``factors``, the runs factorised afresh; else ``None``.
    """

    V: Tensor
    Q: Tensor
    policy: Tensor
    log_policy: Tensor
    iterations: int
    newton_steps: int = 0
    horizon: int | None = None
    factorisations: int | None = None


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
    if not reward.is_floating_point():
        raise TypeError(f"reward: expected a floating tensor, got {reward.dtype}")
    if not torch.isfinite(reward).all():
        raise ValueError("reward: contains NaN or inf")
    if not state_action:
        # A broadcast view (stride 0 over actions): the solvers recognise it and never build (S, A).
        return (reward * mdp.nonterminal).unsqueeze(-1).expand(*reward.shape, A)
    return r * mdp.nonterminal[:, None]


def soft_bellman_backup(mdp: TabularMDP, r_sa: Tensor, V: Tensor) -> tuple[Tensor, Tensor]:
    """One soft Bellman backup. Args: ``r_sa (..., S, A)``, ``V (..., S)``. Returns ``(Q, V_new)``."""
    Q = r_sa + mdp.gamma * mdp.expect_next(V)
    V_new = torch.logsumexp(Q, dim=-1) * mdp.nonterminal
    return Q, V_new


#: Value-iteration sweeps before the first Newton step of soft policy iteration.
WARM_SWEEPS = 10
#: Newton steps allowed (quadratic convergence needs a handful; more means something is wrong).
MAX_NEWTON = 50
#: Krylov steps allowed per inner linear solve of a Newton step.
INNER_MAX_ITER = 3000
#: Between Newton steps, value-iteration sweeps run in chunks of this many (one host
#: synchronisation per chunk, for the residual test).
SWEEP_CHUNK = 10
#: A sweep phase goes on while each chunk cuts the Bellman residual by at least this factor
#: (right after a Newton step the sweeps correct the policy fast; once they slow to
#: value iteration's rate ``gamma^SWEEP_CHUNK`` a Newton step is cheaper).
SWEEP_RATIO = 0.5
#: Chunks allowed in one sweep phase.
MAX_SWEEP_CHUNKS = 50
#: Sweeps run only while the Newton step could be large: while ``max |B(V) - V| / (1 - gamma)``
#: (a bound on that step, in units of the soft-max temperature) is above this. Below it a step
#: changes the policy little, Newton converges quadratically and its linear solves reuse the
#: last factorisation.
NEWTON_RANGE = 0.1
#: MDPs with fewer states run no sweeps: there a Newton step's (dense) solve costs a few backups
#: and either way differs by a few ms; from 256 states the sweeps win clearly (docs/solvers.md).
SWEEP_MIN_STATES = 200
#: Largest relative residual allowed to a Newton step's linear solve (in the max-norm sense: the
#: solvers' 2-norm tolerance is this over ``sqrt(S)``). Looser solves let soft policy iteration
#: stall far from the fixed point at gamma 0.999 when a kept factorisation preconditions them
#: (each step is then no longer a policy improvement): measured with 0.1 on a 9 x 9 grid, and
#: with 1e-3 in the 2-norm on a 300 x 300 grid.
ETA_MAX = 1e-3


def _transitions_action_major(mdp: TabularMDP) -> Tensor:
    """``T`` of the sparse form as a CSR matrix ``(A S, S)``, row ``a S + s`` (cached on the MDP)."""
    T = mdp.__dict__.get("_T_action_major")
    if T is None:
        S, A = mdp.num_states, mdp.num_actions
        K = mdp.next_states.shape[-1]
        rows = torch.arange(A * S, device=mdp.device).view(A, S, 1).expand(A, S, K)
        cols = mdp.next_states.permute(1, 0, 2)
        vals = mdp.next_probs.permute(1, 0, 2)
        keep = vals > 0
        with warnings.catch_warnings():  # "sparse CSR support is in beta": it is the layout we need
            warnings.simplefilter("ignore", UserWarning)
            T = torch.sparse_coo_tensor(torch.stack([rows[keep], cols[keep]]), vals[keep], (A * S, S),
                                        check_invariants=False).coalesce().to_sparse_csr()
        mdp.__dict__["_T_action_major"] = T
    return T


def _scipy_csr(mdp: TabularMDP):
    """:func:`_transitions_action_major` as a scipy CSR matrix sharing its memory (cached; CPU)."""
    M = mdp.__dict__.get("_T_action_major_scipy")
    if M is None:
        import scipy.sparse as sp

        T = _transitions_action_major(mdp)
        M = sp.csr_matrix((T.values().numpy(), T.col_indices().numpy(), T.crow_indices().numpy()), shape=tuple(T.shape))
        mdp.__dict__["_T_action_major_scipy"] = M
    return M


class _Backups:
    """Soft Bellman backups of ``V (S, B)`` (state-major, the batch innermost) for ``r_sa (..., S, A)``.

    On the sparse form without autograd one backup is one sparse product with the action-major
    ``T`` and a logsumexp over the leading action axis (several times faster than
    :func:`soft_bellman_backup`'s reduction over a trailing axis of a few actions); otherwise it is
    :func:`soft_bellman_backup` itself (differentiable, for ``grad="unroll"``).
    """

    def __init__(self, mdp: TabularMDP, r_sa: Tensor):
        S, A = mdp.num_states, mdp.num_actions
        self.mdp, self.batch = mdp, r_sa.shape[:-2]
        self.fast = mdp.is_sparse and not (torch.is_grad_enabled() and r_sa.requires_grad)
        if self.fast:
            self.T = _transitions_action_major(mdp)
            self.scipy = _scipy_csr(mdp) if mdp.device.type == "cpu" else None
            if r_sa.stride(-1) == 0:  # a state reward broadcast over actions
                self.r = r_sa[..., 0].reshape(-1, S).T.unsqueeze(0)  # (1, S, B)
            else:
                self.r = r_sa.reshape(-1, S, A).permute(2, 1, 0).contiguous()  # (A, S, B)
            self.live = mdp.nonterminal.unsqueeze(-1)  # (S, 1)
        else:
            self.r = r_sa.reshape(-1, S, A)

    def __call__(self, V: Tensor):
        """``(policy, B(V))``: ``B(V) (S, B)`` and a function giving the policy ``(B, S, A)`` of its ``Q``."""
        mdp = self.mdp
        if not self.fast:
            Q, BV = soft_bellman_backup(mdp, self.r, V.T)
            return (lambda: torch.softmax(Q, dim=-1)), BV.T
        A, S = mdp.num_actions, mdp.num_states
        E = torch.add(self.r, self._expect(V).view(A, S, -1), alpha=mdp.gamma)  # Q (A, S, B)
        m = E.amax(0)
        E.sub_(m).exp_()  # exp(Q - max_a Q)
        z = E.sum(0)
        V_new = z.log().add_(m).mul_(self.live)
        return (lambda: (E / z).permute(2, 1, 0)), V_new

    def _expect(self, V: Tensor) -> Tensor:
        """``T V``: ``(A S, B)`` for ``V (S, B)``."""
        if self.scipy is not None:  # CPU: scipy's CSR product is ~2x torch's at these sizes
            return torch.from_numpy(self.scipy @ V.numpy())
        if V.shape[1] == 1:
            return torch.mv(self.T, V.view(-1)).unsqueeze(-1)
        return self.T @ V

    def to_state_major(self, V: Tensor) -> Tensor:
        return V.reshape(-1, self.mdp.num_states).T

    def from_state_major(self, V: Tensor) -> Tensor:
        return V.T.reshape(*self.batch, self.mdp.num_states)


def _fixed_point(
    mdp: TabularMDP, r_sa: Tensor, tol: float, max_iter: int, on_nonconvergence: str, *, unroll: bool = False,
    method: str = "auto", linear_method: str = "auto", init: Tensor | None = None,
) -> tuple[Tensor, int, int]:
    # ``(V, Bellman backups, Newton steps)``.
    # Differentiable when called with grad enabled (grad="unroll"); the stopping test is not.
    # Unrolled, the gradient is that of the last iterate, and V converging does not mean its
    # derivative has (from V* = V_0 = 0 the first sweep changes nothing and dV/dr would be I).
    # So also track D = dV/dc for a constant reward shift c, D_k = 1 + gamma P_pi D_{k-1}: P_pi
    # is nonnegative, so D's steps bound those of the derivative along every direction.
    depth = mdp.depth
    if depth is not None and depth <= max_iter:
        # Bounded depth: `depth` backups from 0 are exact, values and (unrolled) derivatives alike.
        return _exact_soft_values(mdp, r_sa, depth), depth, 0
    if method != "vi":
        return _soft_policy_iteration(mdp, r_sa, tol, max_iter, on_nonconvergence, linear_method, unroll=unroll,
                                      init=init, sweeps=method != "pi")
    V = torch.zeros(r_sa.shape[:-1], dtype=r_sa.dtype, device=r_sa.device) if init is None else init
    D = torch.zeros_like(V) if unroll else None
    for it in range(1, max_iter + 1):
        Q, V_new = soft_bellman_backup(mdp, r_sa, V)
        step = (V_new - V).detach().abs().amax()
        V = V_new
        done = bool(step <= tol * V.detach().abs().amax().clamp_min(1.0))
        if unroll:
            with torch.no_grad():
                pi = torch.softmax(Q, dim=-1)
                D_new = (1 + mdp.gamma * (pi * mdp.expect_next(D)).sum(-1)) * mdp.nonterminal
                done = done and bool((D_new - D).abs().amax() <= tol * D_new.abs().amax().clamp_min(1.0))
                D = D_new
        if done:
            return V, it, 0
    _report(
        f"soft value iteration did not converge: tol={tol} not reached within max_iter={max_iter} iterations "
        f"(last step {step.item():.3g}); raise max_iter or tol",
        on_nonconvergence,
    )
    return V, max_iter, 0


def _soft_policy_iteration(
    mdp: TabularMDP, r_sa: Tensor, tol: float, max_iter: int, on_nonconvergence: str, linear_method: str,
    *, unroll: bool = False, init: Tensor | None = None, sweeps: bool = True,
) -> tuple[Tensor, int, int]:
    """Newton's method on ``B(V) = V`` (soft policy iteration): ``V (..., S)``, the backups run
    and the Newton steps taken.

    Starts from ``init (..., S)`` if given, else from :data:`WARM_SWEEPS` value-iteration sweeps from 0.
    With ``sweeps`` (``method="newton"``; MDPs of at least :data:`SWEEP_MIN_STATES` states) each
    Newton step taken far from the fixed point (``max |F| / (1 - gamma) >`` :data:`NEWTON_RANGE`)
    is followed by value-iteration sweeps, in chunks of :data:`SWEEP_CHUNK`, while each chunk
    cuts the residual by :data:`SWEEP_RATIO` and it stays outside that range. From the value of
    the policy just evaluated the sweeps correct the policy where it is far from optimal, quickly
    (on a 100 x 100 grid at gamma 0.99 the residual falls 1000x in 50 sweeps, then slows to
    value iteration's rate): they replace most of the slow "global" Newton steps, each of which
    costs a factorisation (3 instead of 11 there, docs/solvers.md).

    Stops when ``max |B(V) - V| <= tol * max(1, max |V|)`` (one host synchronisation per Newton
    step or chunk of sweeps, none inside the linear solves' cycles). Differentiable when grad is enabled (``unroll``):
    every step is ordinary autograd through the backup and a differentiable linear solve, and it
    always takes at least one Newton step, whose derivative is the implicit one up to ``O(|F|)``
    (``J`` is the exact Jacobian at the iterate, so the step's derivative in ``V`` vanishes).
    """
    linear = solver_plan(mdp, method=linear_method).newton_linear
    backup = _Backups(mdp, r_sa)
    B = math.prod(r_sa.shape[:-2])
    if init is not None:
        V = backup.to_state_major(init)
    else:
        V = torch.zeros(mdp.num_states, B, dtype=r_sa.dtype, device=r_sa.device)
    backups = 0
    for _ in range(0 if init is not None else min(WARM_SWEEPS, max_iter)):
        _, V = backup(V)
        backups += 1
    res = float("inf")

    def residual(F: Tensor, V: Tensor) -> tuple[float, float]:  # one host synchronisation
        with torch.no_grad():
            big, scale = torch.stack([F.abs().amax(), V.abs().amax().clamp_min(1.0)]).tolist()
        return big / scale, big

    far = NEWTON_RANGE * (1 - mdp.gamma)  # absolute residual above which sweeps run
    sweeps = sweeps and mdp.num_states >= SWEEP_MIN_STATES

    for step in range(MAX_NEWTON + 1):
        policy, BV = backup(V)
        backups += 1
        res, absres = residual(BV - V, V)
        swept = sweeps and step > 0 and absres > far and res > tol and backups < max_iter
        if swept:
            # Value-iteration sweeps from the last policy's value: they correct the policy where
            # it is far from optimal, fast at first; they stop once they slow down (then a
            # Newton step is cheaper) or reach Newton's quadratic range.
            for _ in range(MAX_SWEEP_CHUNKS):
                n = min(SWEEP_CHUNK, max_iter - backups)
                prev = res
                for k in range(n):
                    V = BV
                    policy, BV = backup(V)
                    backups += 1
                res, absres = residual(BV - V, V)
                if n < SWEEP_CHUNK or absres <= far or res > SWEEP_RATIO * prev:
                    break
        # Unrolled, the last update must be a Newton step: its derivative is the implicit one up
        # to O(residual) whatever came before, while sweeps only shrink a derivative's error by gamma.
        if res <= tol and (not unroll or (step > 0 and not swept)):
            return backup.from_state_major(V), backups, step
        if step == MAX_NEWTON or backups >= max_iter:
            break
        # Inexact Newton: a relative residual of about the current one keeps the convergence
        # quadratic; the floor stays above what the Krylov solver can reach in floating point.
        # Unrolled, the solve's backward (the same solver, same tolerance) carries the gradient:
        # tight solves keep it exact.
        # The solvers' tolerance is on the 2-norm, which lets the max-norm error be sqrt(S) larger.
        eta = max(min(tol if unroll else res, ETA_MAX) / math.sqrt(mdp.num_states), 1e-13)
        delta = solve_forward(mdp, policy(), (BV - V).T.unsqueeze(-1), method=linear, tol=eta,
                              max_iter=INNER_MAX_ITER, on_nonconvergence="ignore")
        V = V + delta.squeeze(-1).T
    _report(
        f"soft policy iteration did not converge: relative residual {res:.3g} > tol={tol} after {step} Newton "
        f"steps ({linear} linear solves) and {backups} Bellman backups (max_iter={max_iter}); raise max_iter or tol",
        on_nonconvergence,
    )
    return backup.from_state_major(V), backups, step


#: Steps allowed to the kept-factorisation Newton iteration (:func:`_kept_newton`) before it gives up.
MAX_KEPT_STEPS = 100


def _policy_where(mask: Tensor, a, b):
    """The policy function giving ``a()``'s rows where ``mask (B,)`` and ``b()``'s elsewhere."""
    return lambda: torch.where(mask[:, None, None], a(), b())


def _kept_newton(mdp: TabularMDP, r_sa: Tensor, init: Tensor, factors, tol: float, on_nonconvergence: str
                 ) -> tuple[Tensor, int, int]:
    """Newton's method on ``B(V) = V`` from ``init (..., S)`` whose linear solves use ``factors``
    (:class:`~torch_aitl.linsolve.KeptFactors`, one per run), every run on its own: ``V (..., S)``,
    the backups run and the runs factorised afresh.

    Each step is ``V += K^{-1} F(V)`` with the run's kept factorisation ``K`` of
    ``I - gamma P_pi'`` for some earlier policy ``pi'`` (a chord step: one backup and one pair of
    triangular solves). While ``pi'`` is close to the current policy that contracts like
    ``|pi - pi'|``; a run whose rate predicts more than :data:`~torch_aitl.linsolve.CHORD_STEPS`
    further steps (:func:`~torch_aitl.linsolve.refactor_pays`) is factorised afresh at its current
    policy (``factors`` are updated in place), so its next step is an exact Newton step, and a
    chord step that raised a run's residual is taken back and replaced by the exact Newton step
    from where it started (a stale factorisation could otherwise undo a Newton step's progress,
    in a cycle): far from the fixed point every step refactorises (soft policy iteration,
    convergent from anywhere), near it the kept factorisation carries on. No
    value-iteration sweeps: the start is close. A run that has converged takes no more steps.

    A run stops once its residual ``max |B(V) - V| / max(1, max |V|)`` is below ``tol * 1e-2``, or
    below ``tol`` when a step no longer halves it (the rounding floor): tighter than
    :func:`_soft_policy_iteration`'s test, because chord steps end linearly, not quadratically.
    """
    from .linsolve import refactor_pays

    backup = _Backups(mdp, r_sa)
    V = backup.to_state_major(init).clone()  # (S, B)
    B = V.shape[1]
    prev = torch.full((B,), float("inf"), dtype=V.dtype, device=V.device)
    chord = torch.zeros(B, dtype=torch.bool, device=V.device)  # the run's last step used an older factorisation
    made = 0
    last = None  # (V, F, policy) where the last step started
    for backups in range(1, MAX_KEPT_STEPS + 1):
        policy, BV = backup(V)
        F = BV - V
        res = F.abs().amax(0) / V.abs().amax(0).clamp_min(1.0)
        # A chord step that raised the residual is taken back: the run makes an exact Newton step from
        # where it was instead (else a stale factorisation can undo a Newton step's progress, round
        # and round). Soft policy iteration's own steps are kept: it converges from anywhere.
        back = chord & (res > prev)
        pol = policy
        if bool(back.any()):
            b = torch.nonzero(back).squeeze(-1)
            V, F = V.clone(), F.clone()
            V[:, b], F[:, b], res = last[0][:, b], last[1][:, b], torch.where(back, prev, res)
            pol = _policy_where(back, last[2], policy)
        active = (res > 1e-2 * tol) & ((res > tol) | (res <= 0.5 * prev) | back)
        if not bool(active.any()):
            return backup.from_state_major(V), backups, made
        slow = active & (back | refactor_pays(res, torch.where(back, torch.inf, prev), 1e-2 * tol))
        if bool(slow.any()):
            idx = torch.nonzero(slow).squeeze(-1)
            factors.refactor(idx, pol()[idx])
            made += idx.numel()
        chord = active & ~slow
        last = (V, F, pol)
        idx = torch.nonzero(active).squeeze(-1)
        V = V.clone()
        V[:, idx] += factors.solve(idx, F.T[idx].unsqueeze(-1)).squeeze(-1).T
        prev = torch.where(active, res, prev)
    _report(f"soft policy iteration with kept factorisations did not converge within {MAX_KEPT_STEPS} steps "
            f"(relative residual {float(res.max()):.3g} > tol={tol})", on_nonconvergence)
    return backup.from_state_major(V), MAX_KEPT_STEPS, made


def _exact_soft_values(mdp: TabularMDP, r_sa: Tensor, depth: int) -> Tensor:
    """``V (..., S)`` after ``depth`` soft backups from 0: the fixed point of an MDP of that depth.

    On the sparse form without autograd, each state is backed up once, deepest last
    (:func:`torch_aitl.layers.soft_values`): ``O(S A K)`` work instead of ``O(depth S A K)``, and no
    host synchronisation. Otherwise ``depth`` full (differentiable) sweeps.
    """
    if not layers.supports(mdp) or (torch.is_grad_enabled() and r_sa.requires_grad):
        V = torch.zeros(r_sa.shape[:-1], dtype=r_sa.dtype, device=r_sa.device)
        for _ in range(depth):
            _, V = soft_bellman_backup(mdp, r_sa, V)
        return V
    return layers.soft_values(mdp, r_sa)


def _outputs(mdp: TabularMDP, r_sa: Tensor, V: Tensor) -> tuple[Tensor, Tensor]:
    """``Q`` and ``log_policy`` ``(..., S, A)``: one (differentiable) backup of ``V``.

    On the sparse form they are computed state-major, ``(A, S, B)`` with the batch innermost
    (the layout the layered sweep leaves ``V`` in, so no transposition is needed; the
    softmax over actions is then a vectorised reduction over an outer dimension, not one over a
    trailing dimension of size 3), and returned as ``(..., S, A)`` views of that layout.
    """
    if not mdp.is_sparse:
        Q, _ = soft_bellman_backup(mdp, r_sa, V)
        return Q, torch.log_softmax(Q, dim=-1)
    S, A = mdp.num_states, mdp.num_actions
    batch = V.shape[:-1]
    Vs = V.reshape(-1, S).T  # (S, B)
    succ, probs = layers.action_major(mdp)
    nxt = Vs.index_select(0, succ)
    nxt = nxt.view(A, S, -1) if probs is None else (nxt.view(*probs.shape, -1) * probs.unsqueeze(-1)).sum(1)
    if r_sa.stride(-1) == 0:  # a state reward broadcast over actions
        r = r_sa[..., 0].reshape(-1, S).T.unsqueeze(0)  # (1, S, B)
    else:
        r = r_sa.reshape(-1, S, A).permute(2, 1, 0)  # (A, S, B)
    Qs = torch.add(r, nxt, alpha=mdp.gamma)  # (A, S, B)
    lp = torch.log_softmax(Qs, dim=0)
    return Qs.permute(2, 1, 0).reshape(*batch, S, A), lp.permute(2, 1, 0).reshape(*batch, S, A)


def _finite_horizon(mdp: TabularMDP, r_sa: Tensor, horizon: int) -> SoftVIResult:
    """Time-indexed soft backups ``V_H = 0``, ``Q_t = r + gamma T V_{t+1}``, ``V_t = logsumexp_a Q_t``.

    On the sparse form the backups run action-major (``(..., A, S)``: the sums over actions are
    vectorised) and the outputs are ``(..., H, S, A)`` views of that layout.
    """
    V = torch.zeros(r_sa.shape[:-1], dtype=r_sa.dtype, device=r_sa.device)
    Qs, Vs = [], []
    if mdp.is_sparse:
        r_t = r_sa.transpose(-1, -2)  # (..., A, S)
        for _ in range(horizon):
            Qt = torch.add(r_t, layers.expect_next_t(mdp, V), alpha=mdp.gamma)
            V = torch.logsumexp(Qt, dim=-2) * mdp.nonterminal
            Qs.append(Qt)
            Vs.append(V)
        Qt = torch.stack(Qs[::-1], dim=-3)  # (..., H, A, S)
        Q, log_policy = Qt.transpose(-1, -2), torch.log_softmax(Qt, dim=-2).transpose(-1, -2)
    else:
        for _ in range(horizon):
            Q, V = soft_bellman_backup(mdp, r_sa, V)
            Qs.append(Q)
            Vs.append(V)
        Q = torch.stack(Qs[::-1], dim=-3)  # (..., H, S, A)
        log_policy = torch.log_softmax(Q, dim=-1)
    V = torch.stack(Vs[::-1], dim=-2)  # (..., H, S)
    return SoftVIResult(V=V, Q=Q, policy=log_policy.exp(), log_policy=log_policy, iterations=horizon, horizon=horizon)


class _FiniteHorizonSoftVI(torch.autograd.Function):
    """Time-indexed ``V (..., H, S)`` of :func:`_finite_horizon` with a closed-form backward.

    ``dV_t = pi_t . (dr + gamma T dV_{t+1})`` on non-terminal states, so the adjoint of ``V_t`` flows
    forward in time like mass, ``u_0 = g_0``, ``u_t = g_t + gamma sum_{s, a} u_{t-1}(s) pi_{t-1}(a|s)
    T(.|s, a)`` (terminal states masked), and ``dL/dr(s, a) = sum_t u_t(s) pi_t(a|s)``: for
    ``g = e_{s_0}`` at ``t = 0`` that is the discounted state-action occupancy of the ``H`` steps
    from ``s_0``. One pass over time, memory of the policies only (no graph of the backups).
    """

    @staticmethod
    def forward(ctx, r_sa, mdp, horizon):
        with torch.no_grad():
            sol = _finite_horizon(mdp, r_sa, horizon)
        ctx.mdp = mdp
        ctx.save_for_backward(sol.policy)
        return sol.V

    @staticmethod
    def backward(ctx, grad_V):
        (policy,) = ctx.saved_tensors  # (..., H, S, A)
        mdp = ctx.mdp
        live = mdp.nonterminal
        u = grad_V[..., 0, :] * live
        grad_r = policy[..., 0, :, :] * u.unsqueeze(-1)
        for t in range(1, policy.shape[-3]):
            u = (grad_V[..., t, :] + mdp.gamma * mdp.push_forward(policy[..., t - 1, :, :] * u.unsqueeze(-1))) * live
            grad_r = grad_r + policy[..., t, :, :] * u.unsqueeze(-1)
        return grad_r * live[:, None], None, None


def _finite_horizon_implicit(mdp: TabularMDP, r_sa: Tensor, horizon: int) -> SoftVIResult:
    """:func:`_finite_horizon` with ``V`` from :class:`_FiniteHorizonSoftVI`; ``Q`` and the policy are
    one ordinary (differentiable) backup of it, as on the infinite horizon."""
    V = _FiniteHorizonSoftVI.apply(r_sa, mdp, horizon)  # (..., H, S)
    V_next = torch.cat([V[..., 1:, :], torch.zeros_like(V[..., :1, :])], dim=-2)
    Q = r_sa.unsqueeze(-3) + mdp.gamma * mdp.expect_next(V_next)  # (..., H, S, A)
    log_policy = torch.log_softmax(Q, dim=-1)
    return SoftVIResult(V=V, Q=Q, policy=log_policy.exp(), log_policy=log_policy, iterations=horizon, horizon=horizon)


class _ImplicitSoftVI(torch.autograd.Function):
    """``V*(r)`` with the implicit-function-theorem backward (adjoint solve at the fixed point)."""

    @staticmethod
    def forward(ctx, r_sa, mdp, tol, max_iter, on_nonconvergence, adjoint_method, method, linear_method, init):
        with torch.no_grad():
            V, iters, newton = _fixed_point(mdp, r_sa, tol, max_iter, on_nonconvergence, method=method,
                                            linear_method=linear_method, init=init)
        ctx.mdp, ctx.tol, ctx.method = mdp, tol, adjoint_method
        ctx.save_for_backward(r_sa, V)
        return V, torch.tensor([iters, newton])

    @staticmethod
    def backward(ctx, grad_V, _grad_counts):
        r_sa, V = ctx.saved_tensors
        mdp = ctx.mdp
        with torch.no_grad():  # the policy at the fixed point, recomputed: forward-only calls never need it
            policy = _outputs(mdp, r_sa, V)[1].exp()
        # GMRES cannot go below its rounding floor in low precision (krylov_tol).
        tol = max(ctx.tol, krylov_tol(V.dtype)) if choose_method(mdp, ctx.method) == "gmres" else ctx.tol
        u = solve_transposed(mdp, policy, grad_V * mdp.nonterminal, method=ctx.method, tol=tol)
        grad_r = policy * (u * mdp.nonterminal).unsqueeze(-1)
        return grad_r, None, None, None, None, None, None, None, None


def _check_init(init: Tensor | None, r_sa: Tensor) -> Tensor | None:
    """``init`` as a constant of ``V``'s shape, dtype and device, or a clear error."""
    if init is None:
        return None
    if not isinstance(init, Tensor):
        raise TypeError(f"init: expected a tensor of shape {tuple(r_sa.shape[:-1])} (a value guess), got {type(init).__name__}")
    if tuple(init.shape) != tuple(r_sa.shape[:-1]):
        raise ValueError(f"init: expected shape {tuple(r_sa.shape[:-1])} (the reward's without the action axis), "
                         f"got {tuple(init.shape)}")
    init = init.detach().to(dtype=r_sa.dtype, device=r_sa.device)
    if not bool(torch.isfinite(init).all()):
        raise ValueError("init: expected finite values, got NaN or inf")
    return init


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
    horizon: int | None = None,
    method: str = "auto",
    linear_method: str = "auto",
    init: Tensor | None = None,
    factors=None,
) -> SoftVIResult:
    """Soft value iteration for one or many rewards at once.

    Args:
        mdp: the MDP.
        reward: ``(S,)`` or batched ``(B, ..., S)`` state rewards; with ``state_action=True``,
            ``(..., S, A)`` state-action rewards. The flag, not the shape, decides.
        state_action: whether ``reward`` is indexed by ``(s, a)``.
        tol: relative stopping tolerance on the Bellman residual ``max |B(V) - V|`` (for value
            iteration the step ``max |V_{k+1} - V_k|``, the same thing; default 1e-12 in float64,
            1e-6 otherwise), scaled by ``max(1, max |V|)`` so large rewards stop too. The error
            in ``V`` is at most ``tol * gamma / (1 - gamma)`` of that scale; soft policy
            iteration usually ends far below it (its last step squares the residual).
        max_iter: budget of Bellman backups.
        grad: ``"implicit"`` (adjoint solve at the fixed point) or ``"unroll"`` (autograd through
            the iterations, run until their derivative has converged too).
        on_nonconvergence: ``"raise"`` (:class:`ConvergenceError`), ``"warn"`` or ``"ignore"``.
        adjoint_method: linear solver for the implicit backward, one of
            :data:`~torch_aitl.evaluation.METHODS` (``"auto"``: :func:`~torch_aitl.evaluation.choose_method`).
        horizon: ``None`` (default) for the infinite-horizon fixed point. An integer ``H`` gives
            the finite-horizon, time-indexed solution instead: ``V_H = 0``,
            ``Q_t(s, a) = r(s, a) + gamma sum_s' T(s'|s,a) V_{t+1}(s')``, ``V_t = logsumexp_a Q_t``
            for ``t = H-1 .. 0`` (``H - t`` steps to go; imitation's ``mce_partition_fh``), for
            any ``gamma`` in ``[0, 1]``. Gradients are exact either way: ``grad="implicit"`` by
            the closed form (the adjoint flows forward in time as an occupancy,
            :class:`_FiniteHorizonSoftVI`), ``grad="unroll"`` by autograd through the ``H``
            backups; ``tol``, ``max_iter``, ``method``, ``adjoint_method`` and ``init`` do not apply.
            The infinite horizon at ``gamma = 1`` needs a proper MDP
            (:meth:`~torch_aitl.mdp.TabularMDP.check_proper`, a ``ValueError`` otherwise).
        method: on an MDP with cycles, ``"newton"`` (soft policy iteration with value-iteration
            sweeps between its steps far from the fixed point), ``"pi"`` (plain soft policy
            iteration: a Newton step after every backup) or ``"vi"`` (plain soft value
            iteration); ``"auto"`` is ``"newton"`` (measured, docs/solvers.md). Bounded depth is
            always exact.
        linear_method: the linear solver of the Newton steps (as ``adjoint_method``).
        init: a starting guess ``V0`` of shape ``V``'s (``reward``'s without the action axis),
            e.g. the solution for a nearby reward: Newton then starts from it (no warm-up sweeps),
            and needs as many steps as its distance asks (2-7 for a teaching step's move,
            docs/solvers.md, *The solver policy*). It changes where the iteration starts, not the
            fixed point it stops at (within ``tol``), nor the gradients (``grad="unroll"`` with
            ``method="vi"`` still runs until the derivative, which starts from 0, has converged).
            Unused where the solution is exact (bounded depth, ``horizon``).
        factors: with ``init``, a :class:`~torch_aitl.linsolve.KeptFactors` of ``R`` runs (``reward``
            ``(R, S)``) for policies near the solution's, e.g. the last solve's: Newton's linear
            solves then use them (:func:`_kept_newton`: a few triangular solves per step, a fresh
            factorisation only for a run whose step stops paying), and they are updated in place.
            The same fixed point (a tighter stopping test than without); without autograd only.

    On an MDP of bounded :attr:`~torch_aitl.mdp.TabularMDP.depth` ``D`` (every trajectory reaches
    a terminal state within ``D`` steps, as in the car world) the fixed point is reached exactly
    after ``D`` backups; those are run without a stopping test and ``iterations == D``.

    Returns:
        :class:`SoftVIResult` with ``V (..., S)``, ``Q``, ``policy``, ``log_policy`` ``(..., S, A)``;
        with ``horizon=H``, time-indexed ``V (..., H, S)`` and ``Q``, ``policy``, ``log_policy``
        ``(..., H, S, A)`` (``[..., t, s, a]``: at time ``t``).
    """
    if grad not in ("implicit", "unroll"):
        raise ValueError(f"grad: expected 'implicit' or 'unroll', got {grad!r}")
    if max_iter < 1:
        raise ValueError(f"max_iter: expected >= 1, got {max_iter}")
    if method not in ("auto", "newton", "pi", "vi"):
        raise ValueError(f"method: expected 'auto', 'newton', 'pi' or 'vi', got {method!r}")
    for m in (linear_method, adjoint_method):
        choose_method(mdp, m)  # validates the name
    r_sa = _state_action_reward(mdp, reward, state_action)
    if r_sa.dtype != mdp.dtype:
        raise TypeError(f"reward: dtype {r_sa.dtype} differs from the MDP's {mdp.dtype}; convert one of them")
    if horizon is not None:
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon: expected a positive number of steps (or None for infinite), got {horizon!r}")
        if grad == "implicit" and torch.is_grad_enabled() and r_sa.requires_grad:
            return _finite_horizon_implicit(mdp, r_sa, int(horizon))
        return _finite_horizon(mdp, r_sa, int(horizon))
    if mdp.gamma == 1.0:
        mdp.check_proper("soft value iteration at gamma = 1 on the infinite horizon")
    tol = default_tol(r_sa.dtype) if tol is None else float(tol)
    init = _check_init(init, r_sa)
    needs_grad = torch.is_grad_enabled() and r_sa.requires_grad
    made = None
    if factors is not None and init is not None and mdp.depth is not None:
        factors = None  # exact from nothing: nothing to reuse
    if factors is not None and init is not None and not needs_grad:
        if r_sa.dim() != 3 or r_sa.shape[0] != factors.runs:
            raise ValueError(f"factors: kept for {factors.runs} runs, expected a reward of shape ({factors.runs}, S)"
                             f"{'' if not state_action else ', A'}, got {tuple(reward.shape)}")
        with torch.no_grad():
            V, iters, made = _kept_newton(mdp, r_sa, init, factors, tol, on_nonconvergence)
        newton = iters - 1
    elif not needs_grad:  # nothing to differentiate
        with torch.no_grad():
            V, iters, newton = _fixed_point(mdp, r_sa, tol, max_iter, on_nonconvergence, method=method,
                                            linear_method=linear_method, init=init)
    elif grad == "implicit":
        V, counts = _ImplicitSoftVI.apply(r_sa, mdp, tol, max_iter, on_nonconvergence, adjoint_method, method,
                                         linear_method, init)
        iters, newton = (int(x) for x in counts)
    else:
        V, iters, newton = _fixed_point(mdp, r_sa, tol, max_iter, on_nonconvergence, unroll=True, method=method,
                                linear_method=linear_method, init=init)
    Q, log_policy = _outputs(mdp, r_sa, V)
    return SoftVIResult(V=V, Q=Q, policy=log_policy.exp(), log_policy=log_policy, iterations=iters,
                        newton_steps=newton, factorisations=made)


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
    if mdp.gamma == 1.0:
        mdp.check_proper("value iteration at gamma = 1")
    tol = default_tol(r_sa.dtype) if tol is None else float(tol)
    V = torch.zeros(r_sa.shape[:-1], dtype=r_sa.dtype, device=r_sa.device)
    depth = mdp.depth
    if depth is not None and depth <= max_iter:  # exact after `depth` backups
        for _ in range(depth):
            V = (r_sa + mdp.gamma * mdp.expect_next(V)).amax(-1) * mdp.nonterminal
        it = depth
    else:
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
