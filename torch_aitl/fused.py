"""Soft value iteration and policy evaluation fused into one pass over the depth layers.

The learner's step needs, for the reward ``r`` of every run, the soft-optimal policy ``pi`` and
the solution ``X = rhs + gamma P_pi X`` (feature expectations and values from every state). On
a sparse MDP of bounded depth (:class:`~torch_aitl.mdp.Layers`, the car world) both are one
update per state, deepest last; :func:`soft_evaluate` does the two passes back to back:

1. soft VI, layer by layer: ``Q = r + gamma E[V(s')]``, ``V = logsumexp_a Q`` and, from the
   same exponentials, ``pi = exp(Q - V)`` written straight into the depth-ordered weights;
2. policy evaluation, layer by layer: ``X[layer] = rhs[layer] + sum_j w_j X[succ_j]`` with
   ``w = gamma pi`` summed over repeated successors (``Layers.merged``).

Compared with ``soft_value_iteration`` followed by ``solve_forward`` it skips the backup that
recomputes ``Q`` from ``V``, the re-sorting of the policy into depth order and every temporary
of the evaluation sweep. At the paper's size the cost is per-operation overhead, so the buffers
of a (batch, columns) shape are kept (:class:`_Workspace`, per thread, only while small) with
every per-layer view made once: a layer is then 9 + 3 tensor operations and no views. The
numbers equal the two-step path's to rounding (``tests/test_fused.py``).

No autograd: the outputs are constants (``policy_stats`` detaches them anyway).
"""

from __future__ import annotations

import math
import threading

import torch

from .mdp import Layers, TabularMDP, Tensor

#: Workspaces larger than this are not kept (large MDPs: allocation is cheap next to the work).
CACHE_BYTES = 32 * 2**20
#: Workspaces kept per MDP and thread (distinct batch sizes or column counts).
CACHE_ENTRIES = 8
#: Widths (distinct successors per state) up to which a layer is a chain of ``addcmul``.
CHAIN_WIDTH = 3


def supports(mdp: TabularMDP) -> bool:
    """Whether :func:`soft_evaluate` applies: a sparse MDP with bounded depth."""
    return mdp._layers() is not None


class _Workspace:
    """Buffers for batch size ``B`` and ``k`` right-hand-side columns, and their per-layer views.

    Depth order throughout (``Layers.order``), batch innermost: ``r, V (S, B)``,
    ``Pi (A, S, B)``, ``X (S, k, B)``; per layer ``d`` with ``n`` states, contiguous views for
    the gathered successor values ``(A K n, B)`` / rows ``(M n, k, B)``, ``Q (A, n, B)`` and the
    row maxima and sums ``(n, B)``, each role one buffer shared by all layers.
    """

    def __init__(self, L: Layers, B: int, k: int, dtype: torch.dtype, device: torch.device) -> None:
        A, K = L.shape
        S = L.order.numel()
        D = len(L.bounds) - 2
        self.nbytes = 0

        def buf(*shape):
            t = torch.empty(*shape, dtype=dtype, device=device)
            self.nbytes += t.numel() * t.element_size()
            return t

        # Per-layer temporaries share one buffer per role (sized for the widest layer): the
        # layers run one after another, and a small workspace stays in cache.
        n_max = max(L.bounds[d + 1] - L.bounds[d] for d in range(D + 1))
        pools: dict[str, Tensor] = {}

        def scratch(role, n, shape_of):
            """A view ``shape_of(n)`` into the buffer of ``role``, sized ``shape_of(n_max)``."""
            if role not in pools:
                pools[role] = buf(math.prod(shape_of(n_max)))
            shape = shape_of(n)
            return pools[role][:math.prod(shape)].view(*shape)

        self.r, self.V, self.Pi, self.X, self.rs = buf(S, B), buf(S, B), buf(A, S, B), buf(S, k, B), buf(S, k)
        self.wp = buf(A, S, B)  # gamma * pi
        self.wk = buf(A, K, S, B) if K > 1 else None  # gamma * pi * T
        if L.merged is not None:
            self.width, _, usucc = L.merged
            self.wm = buf(self.width * S, B)
            w = self.wm.view(self.width, S, 1, B)
        else:
            self.width, usucc, self.wm = A * K, L.succ, None
            w = (self.wk if K > 1 else self.wp).view(A * K, S, 1, B)
        wide = self.width > CHAIN_WIDTH
        self.vi, self.fw = [], []
        for d in range(D + 1):
            lo, hi = L.bounds[d], L.bounds[d + 1]
            n = hi - lo
            gv = scratch("gv", n, lambda m: (A * K * m, B))
            if K > 1:
                gp, nx = scratch("gp", n, lambda m: (A, K, m, B)), scratch("nx", n, lambda m: (A, m, B))
                probs = L.probs[d].unsqueeze(-1)
            else:
                gp, nx, probs = None, gv.view(A, n, B), None
            self.vi.append((L.succ[d], gv, gp, probs, nx, self.r[lo:hi], scratch("Q", n, lambda m: (A, m, B)),
                            scratch("max", n, lambda m: (m, B)), scratch("sum", n, lambda m: (m, B)),
                            self.Pi[:, lo:hi], self.V[lo:hi]))
            if d == 0:  # terminal states are never evaluated
                continue
            gx = scratch("gx", n, lambda m: (self.width * m, k, B))
            gxv, wd = gx.view(self.width, n, k, B), w[:, lo:hi]
            chain = None if wide else (gxv.unbind(0), wd.unbind(0))
            full = ((gxv, wd, scratch("prod", n, lambda m: (self.width, m, k, B)), scratch("tot", n, lambda m: (m, k, B)))
                    if wide else None)
            self.fw.append((usucc[d], gx, chain, full, self.rs[lo:hi].unsqueeze(-1), self.X[lo:hi]))
        self.terminal = slice(L.bounds[0], L.bounds[1])


def _workspace(L: Layers, B: int, k: int, dtype: torch.dtype, device: torch.device) -> _Workspace:
    """The cached workspace of ``L`` for this thread and shape (a new one if too large to keep)."""
    cache = L.__dict__.setdefault("_workspaces", {})
    key = (threading.get_ident(), B, k, dtype, str(device))
    ws = cache.get(key)
    if ws is None:
        ws = _Workspace(L, B, k, dtype, device)
        if ws.nbytes <= CACHE_BYTES:
            if len(cache) >= CACHE_ENTRIES:
                cache.pop(next(iter(cache)))
            cache[key] = ws
    return ws


@torch.no_grad()
def soft_evaluate(mdp: TabularMDP, reward: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """The soft-optimal policy of ``reward`` and ``X = rhs + gamma P_pi X`` under it, in one pass.

    Args:
        mdp: sparse with bounded depth (:func:`supports`).
        reward: ``(..., S)`` state reward (terminal states are masked, as everywhere).
        rhs: ``(S, k)`` shared by the whole batch, e.g. ``mdp.features_masked``.

    Returns:
        ``policy (..., S, A)`` and ``X (..., S, k)``: the same numbers as
        ``soft_value_iteration(mdp, reward).policy`` and ``solve_forward(mdp, policy, rhs)``.
    """
    L = mdp._layers()
    if L is None:
        raise ValueError("soft_evaluate: needs a sparse MDP of bounded depth (mdp.depth is None or the form is dense)")
    S, A = mdp.num_states, mdp.num_actions
    if not isinstance(reward, Tensor) or not reward.is_floating_point():
        raise TypeError(f"reward: expected a floating tensor, got {type(reward).__name__}")
    if reward.dim() < 1 or reward.shape[-1] != S:
        raise ValueError(f"reward: expected shape (..., S) = (..., {S}), got {tuple(reward.shape)}")
    if rhs.dim() != 2 or rhs.shape[0] != S:
        raise ValueError(f"rhs: expected shape (S, k) = ({S}, k), got {tuple(rhs.shape)}")
    for name, t in (("reward", reward), ("rhs", rhs)):
        if t.dtype != mdp.dtype or t.device != mdp.device:
            raise ValueError(f"{name}: expected the MDP's dtype and device ({mdp.dtype}, {mdp.device}), "
                             f"got ({t.dtype}, {t.device})")
    # One reduction instead of an elementwise test: a NaN or inf anywhere makes the sum non-finite
    # (the exact test then only runs to tell an overflowing sum of finite values apart).
    if not math.isfinite(float(reward.sum())) and not bool(torch.isfinite(reward).all()):
        raise ValueError("reward: contains NaN or inf")
    batch = reward.shape[:-1]
    B, k, g = math.prod(batch), rhs.shape[1], mdp.gamma
    ws = _workspace(L, B, k, mdp.dtype, mdp.device)
    torch.index_select((reward * mdp.nonterminal).reshape(B, S).T, 0, L.order, out=ws.r)
    ws.V[ws.terminal].zero_()
    # 1. soft VI: every state once, deepest last; the policy from the same exponentials.
    for succ, gv, gp, probs, nx, r, Q, mx, sm, pi, V in ws.vi[1:]:
        torch.index_select(ws.V, 0, succ, out=gv)
        if gp is not None:
            torch.mul(gv.view(gp.shape), probs, out=gp)
            torch.sum(gp, 1, out=nx)
        torch.add(r, nx, alpha=g, out=Q)
        torch.amax(Q, 0, out=mx)
        Q.sub_(mx).exp_()
        torch.sum(Q, 0, out=sm)
        torch.div(Q, sm, out=pi)
        torch.log(sm, out=V).add_(mx)
    # Terminal states: their values stay 0; their (unused) policy is the softmax of their Q.
    # (The backup is written out again rather than shared with the loop through a helper: the
    # call cost 3-5 % of the whole batched experiment in three A/B runs.)
    succ, gv, gp, probs, nx, r, Q, mx, sm, pi, _ = ws.vi[0]
    torch.index_select(ws.V, 0, succ, out=gv)
    if gp is not None:
        torch.mul(gv.view(gp.shape), probs, out=gp)
        torch.sum(gp, 1, out=nx)
    torch.add(r, nx, alpha=g, out=Q)
    pi.copy_(torch.softmax(Q, 0))
    # 2. evaluation weights gamma * pi (* T), summed over repeated successors.
    torch.mul(ws.Pi, g, out=ws.wp)
    if ws.wk is not None:
        torch.mul(ws.wp.unsqueeze(1), L.probs_all.unsqueeze(-1), out=ws.wk)
    if L.merged is not None:
        ws.wm.zero_().index_add_(0, L.merged[1], (ws.wk if ws.wk is not None else ws.wp).view(-1, B))
    torch.index_select(rhs, 0, L.order, out=ws.rs)
    ws.X[ws.terminal].copy_(ws.rs[ws.terminal].unsqueeze(-1).expand(-1, k, B))
    for succ, gx, chain, full, rs, X in ws.fw:
        torch.index_select(ws.X, 0, succ, out=gx)
        if chain is not None:
            rows, w = chain
            torch.addcmul(rs, rows[0], w[0], out=X)
            for j in range(1, len(rows)):
                X.addcmul_(rows[j], w[j])
        else:
            gxv, wd, prod, tot = full
            torch.mul(gxv, wd, out=prod)
            torch.sum(prod, 0, out=tot)
            torch.add(rs, tot, out=X)
    policy = ws.Pi.index_select(1, L.inverse).permute(2, 1, 0).reshape(*batch, S, A)
    X = ws.X.index_select(0, L.inverse).permute(2, 0, 1).reshape(*batch, S, k)
    return policy, X
