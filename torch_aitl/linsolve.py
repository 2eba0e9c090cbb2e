"""Linear solvers for the systems of a fixed policy: ``(I - gamma P_pi) X = B`` and its transpose.

``P_pi[s, s'] = sum_a pi(a|s) T(s'|s,a)`` with terminal rows zeroed (:mod:`torch_aitl.evaluation`
states the two systems and what they give). Here ``P_pi`` is a sparse matrix: its pattern (the
distinct ``(s, s')`` pairs with some ``T(s'|s,a) > 0``) is found once per MDP and cached
(:func:`pattern`); a policy only fills in the values, ``pi(a|s) T(s'|s,a)`` summed over actions
and repeated successors, with one ``index_add``. A batch of ``B`` policies is one block-diagonal
matrix, so one sparse product applies all of them to all right-hand-side columns.

Methods (every one selectable; ``"auto"`` is chosen in :mod:`torch_aitl.evaluation`):

* :func:`gmres`: restarted GMRES, batched over the policies and the right-hand-side columns
  (each column its own Krylov space, the Arnoldi steps of all columns run together as batched
  tensor ops), in torch, so it runs wherever the tensors live. One host synchronisation per
  restart cycle (the convergence test), none inside a cycle. Warm starts (``x0``) are what
  make it cheap inside soft policy iteration, where consecutive systems differ little.
* :func:`splu`: ``scipy.sparse.linalg.splu``, factor once per policy, solve all columns (CPU,
  float64/float32; the batch is a loop over factorisations, which is the unit of work here).
* dense LU (``torch.linalg.solve``) and the Neumann series stay in :mod:`torch_aitl.evaluation`.

:func:`policy_solve` is the differentiable entry point: an ``autograd.Function`` whose backward
is the adjoint system solved by the same method (``dX = A^{-1} (dB + gamma dP X)``, so the
gradient of the right-hand side is the transposed solve and that of the policy is
``gamma * nonterminal(s) * sum_k U[s, k] (T X_k)[s, a]``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

from .mdp import TabularMDP, Tensor

__all__ = ["ConvergenceError", "report", "default_sweeps", "Pattern", "pattern", "policy_matrix_values", "apply", "gmres", "splu", "policy_solve",
           "KeptFactors", "CHORD_STEPS", "refactor_pays"]

#: Default restart length of :func:`gmres` (Krylov vectors kept per column).
RESTART = 40
#: Memory for the Krylov basis above which the restart length is shortened.
BASIS_BYTES = 2 * 2**30


class ConvergenceError(RuntimeError):
    """An iterative solver did not reach its tolerance within its iteration budget."""


def report(msg: str, on_nonconvergence: str) -> None:
    """Act on a solver that missed its tolerance: ``"raise"``, ``"warn"`` or ``"ignore"``."""
    if on_nonconvergence == "raise":
        raise ConvergenceError(msg)
    if on_nonconvergence == "warn":
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    elif on_nonconvergence != "ignore":
        raise ValueError(f"on_nonconvergence: expected 'raise', 'warn' or 'ignore', got {on_nonconvergence!r}")


@dataclass
class Pattern:
    """The sparsity pattern of ``P_pi`` for every policy of one MDP.

    Attributes:
        entry_slot: ``(E,)`` for each transition entry ``(s, a, successor)``, its non-zero slot.
        entry_sa: ``(E,)`` the flat ``s * A + a`` of each entry; ``entry_prob``: ``(E,)`` ``T``.
        crow, col: CSR structure of ``P_pi`` (``(S + 1,)``, ``(nnz,)``), rows sorted by column.
        t_perm, t_crow, t_col: the CSR structure of ``P_pi^T``; ``t_perm`` reorders the values.
    """

    S: int
    entry_slot: Tensor
    entry_sa: Tensor
    entry_prob: Tensor
    crow: Tensor
    col: Tensor
    t_perm: Tensor
    t_crow: Tensor
    t_col: Tensor

    @property
    def nnz(self) -> int:
        return int(self.col.numel())


@torch.no_grad()
def pattern(mdp: TabularMDP) -> Pattern:
    """The cached :class:`Pattern` of ``mdp``'s policy matrices (built on first use)."""
    if "_pattern" in mdp.__dict__:
        return mdp.__dict__["_pattern"]
    S, A = mdp.num_states, mdp.num_actions
    if mdp.is_sparse:
        K = mdp.next_states.shape[-1]
        prob = mdp.next_probs.reshape(-1)
        succ = mdp.next_states.reshape(-1)
        sa = torch.arange(S * A, device=mdp.device).repeat_interleave(K)
    else:
        nz = torch.nonzero(mdp.transitions.reshape(S * A, S) > 0)
        sa, succ = nz[:, 0], nz[:, 1]
        prob = mdp.transitions.reshape(S * A, S)[sa, succ]
    keep = prob > 0
    sa, succ, prob = sa[keep], succ[keep], prob[keep]
    row = torch.div(sa, A, rounding_mode="floor")
    keys, slot = torch.unique(row * S + succ, return_inverse=True)  # sorted by (row, col)
    rows, cols = torch.div(keys, S, rounding_mode="floor"), keys % S
    crow = torch.zeros(S + 1, dtype=torch.long, device=mdp.device)
    crow[1:] = torch.bincount(rows, minlength=S).cumsum(0)
    t_perm = torch.argsort(cols * S + rows)
    t_crow = torch.zeros(S + 1, dtype=torch.long, device=mdp.device)
    t_crow[1:] = torch.bincount(cols, minlength=S).cumsum(0)
    pat = Pattern(S, slot, sa, prob, crow, cols, t_perm, t_crow, rows[t_perm])
    mdp.__dict__["_pattern"] = pat
    return pat


def policy_matrix_values(mdp: TabularMDP, policy: Tensor) -> Tensor:
    """The non-zeros of ``P_pi`` in :func:`pattern`'s CSR order, ``(B, nnz)`` for ``policy (B, S, A)``."""
    pat = pattern(mdp)
    B = policy.shape[0]
    w = (policy * mdp.nonterminal[:, None]).reshape(B, -1)  # terminal rows absorb: zero
    contrib = w.index_select(1, pat.entry_sa) * pat.entry_prob
    return torch.zeros(B, pat.nnz, dtype=policy.dtype, device=policy.device).index_add_(1, pat.entry_slot, contrib)


def _block_csr(pat: Pattern, values: Tensor, transposed: bool) -> Tensor:
    """The block-diagonal ``(B S, B S)`` CSR matrix of ``B`` policies' ``P_pi`` (or ``P_pi^T``)."""
    B, nnz = values.shape
    S = pat.S
    crow, col = (pat.t_crow, pat.t_col) if transposed else (pat.crow, pat.col)
    if transposed:
        values = values.index_select(1, pat.t_perm)
    off = torch.arange(B, device=values.device)
    crow_b = torch.cat([(crow[:-1][None] + nnz * off[:, None]).reshape(-1), crow.new_full((1,), B * nnz)])
    col_b = (col[None] + S * off[:, None]).reshape(-1)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": it is the layout we need
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow_b, col_b, values.reshape(-1), (B * S, B * S), check_invariants=False)


def apply(M: Tensor, gamma: float, X: Tensor) -> Tensor:
    """``X - gamma M X`` for the block matrix ``M`` and ``X (B, S, C)``."""
    B, S, C = X.shape
    return X - gamma * (M @ X.reshape(B * S, C)).view(B, S, C)


def _powers(M: Tensor, gamma: float, v: Tensor, p: int, *, accumulate: bool) -> Tensor:
    """In the Krylov layout ``v (B, C, S)``: ``(gamma M)^p v``, or with ``accumulate``
    ``sum_{i<p} (gamma M)^i v`` (the Neumann polynomial preconditioner applied to ``v``)."""
    B, C, S = v.shape
    x = v.transpose(1, 2).reshape(B * S, C)
    acc = x.clone() if accumulate else None
    for i in range(p if not accumulate else p - 1):
        x = gamma * (M @ x)
        if accumulate:
            acc += x
    return (acc if accumulate else x).view(B, S, C).transpose(1, 2)


def default_sweeps(gamma: float) -> int:
    """Degree of the Neumann preconditioner: about ``0.1 / (1 - gamma)``, between 1 and 50."""
    return int(min(50, max(1, round(0.1 / max(1.0 - gamma, 1e-12)))))


def gmres(
    mdp: TabularMDP,
    values: Tensor,
    rhs: Tensor,
    *,
    transposed: bool = False,
    x0: Tensor | None = None,
    tol: float = 1e-12,
    max_iter: int = 5000,
    restart: int | None = None,
    sweeps: int | None = None,
    on_nonconvergence: str = "raise",
) -> tuple[Tensor, float]:
    """Restarted GMRES for ``(I - gamma P_pi) X = rhs`` (or the transpose), every column at once.

    Args:
        values: ``(B, nnz)`` from :func:`policy_matrix_values`.
        rhs: ``(B, S, C)``.
        x0: ``(B, S, C)`` initial guess (default 0).
        tol: stop when every column's residual ``||rhs - A X||_2 <= tol ||rhs||_2``.
        max_iter: Krylov steps per column, all cycles together.
        restart: Krylov vectors per cycle (default :data:`RESTART`, fewer if the basis would
            exceed :data:`BASIS_BYTES`).
        sweeps: degree ``p`` of the right preconditioner ``M = sum_{i<p} (gamma P)^i`` (the first
            ``p`` terms of the Neumann series; default :func:`default_sweeps`). Then
            ``A M = I - (gamma P)^p``: each Krylov step costs ``p`` sparse products but one
            orthogonalisation, and a cycle of ``m`` steps builds a polynomial of degree ``m p``,
            which keeps restarted GMRES from stagnating at ``gamma`` near 1.

    Returns:
        ``X (B, S, C)`` and the largest relative residual reached.

    Raises:
        ConvergenceError: naming the residual reached, if ``tol`` is not met within ``max_iter``
            (``on_nonconvergence="raise"``; ``"warn"`` warns, ``"ignore"`` returns the last iterate).
    """
    if rhs.dtype != torch.float64:
        # Low precision stalls far above its epsilon at gamma near 1 (the Krylov basis loses
        # orthogonality): iterate in float64, answer in the caller's dtype.
        X, worst = gmres(mdp, values.double(), rhs.double(), transposed=transposed,
                         x0=None if x0 is None else x0.double(), tol=tol, max_iter=max_iter, restart=restart,
                         sweeps=sweeps, on_nonconvergence=on_nonconvergence)
        return X.to(rhs.dtype), worst
    B, S, C = rhs.shape
    gamma = mdp.gamma
    M = _block_csr(pattern(mdp), values, transposed)
    if restart is None:
        per_vec = B * S * C * rhs.element_size()
        restart = max(5, min(RESTART, BASIS_BYTES // max(per_vec, 1) - 1))
    m = int(max(1, min(restart, max_iter)))
    p = default_sweeps(gamma) if sweeps is None else int(sweeps)
    if p < 1:
        raise ValueError(f"sweeps: expected >= 1, got {sweeps}")
    tiny = torch.finfo(rhs.dtype).tiny
    # Krylov layout (B, C, S): each column's basis is a (steps, S) matrix, so the Gram-Schmidt
    # products are batched matrix-vector products over (B, C) with no copies.
    b = rhs.transpose(1, 2)
    X = torch.zeros_like(b) if x0 is None else x0.transpose(1, 2).clone()
    bnorm = torch.linalg.vector_norm(b, dim=-1).clamp_min(tiny)  # (B, C)
    R = b - X + _powers(M, gamma, X, 1, accumulate=False) if x0 is not None else b.clone()
    done, stalled, last = 0, 0, float("inf")
    V = torch.empty(B, C, m + 1, S, dtype=rhs.dtype, device=rhs.device)
    H = torch.zeros(B, C, m + 1, m, dtype=rhs.dtype, device=rhs.device)
    while True:
        beta = torch.linalg.vector_norm(R, dim=-1)  # (B, C)
        worst = float((beta / bnorm).max())
        if worst <= tol:
            return X.transpose(1, 2).contiguous(), worst
        if done >= max_iter:
            break
        # Rounding floor: a residual that no longer shrinks over 3 cycles will not reach tol.
        stalled = stalled + 1 if worst > 0.9 * last else 0
        last = min(last, worst)
        if stalled >= 3:
            break
        steps = min(m, max_iter - done)
        V[:, :, 0] = R / beta.clamp_min(tiny).unsqueeze(-1)
        H.zero_()
        for j in range(steps):
            v = V[:, :, j]
            w = (v - _powers(M, gamma, v, p, accumulate=False)).unsqueeze(-1)  # A M v, (B, C, S, 1)
            # Classical Gram-Schmidt, twice ("twice is enough"): batched and stable.
            basis = V[:, :, : j + 1]  # (B, C, j + 1, S)
            h = basis @ w
            w = w - basis.transpose(-1, -2) @ h
            h2 = basis @ w
            w = w - basis.transpose(-1, -2) @ h2
            hn = torch.linalg.vector_norm(w, dim=(-2, -1))  # (B, C)
            H[..., : j + 1, j] = (h + h2).squeeze(-1)
            H[..., j + 1, j] = hn
            # A column whose space is exhausted (hn = 0: solved exactly) gets a zero vector.
            V[:, :, j + 1] = w.squeeze(-1) / torch.where(hn > tiny, hn, torch.ones_like(hn)).unsqueeze(-1)
        done += steps
        # Least squares min ||beta e1 - H y|| by QR of the small (steps + 1, steps) Hessenberg
        # matrices; directions that added nothing (zero diagonal of R) get y = 0.
        Q, Rt = torch.linalg.qr(H[..., : steps + 1, :steps])
        g = beta.unsqueeze(-1) * Q[..., 0, :]  # (B, C, steps)
        diag = Rt.diagonal(dim1=-2, dim2=-1)
        ok = diag.abs() > 1e-14 * diag.abs().amax(-1, keepdim=True).clamp_min(tiny)
        Rt = Rt + torch.diag_embed(torch.where(ok, torch.zeros_like(diag), torch.ones_like(diag)))
        g = torch.where(ok, g, torch.zeros_like(g))
        y = torch.linalg.solve_triangular(Rt, g.unsqueeze(-1), upper=True)  # (B, C, steps, 1)
        X = X + _powers(M, gamma, (V[:, :, :steps].transpose(-1, -2) @ y).squeeze(-1), p, accumulate=True)
        R = b - X + _powers(M, gamma, X, 1, accumulate=False)  # the true residual: no drift across restarts
    why = "stalled" if stalled >= 3 else f"max_iter={max_iter}"
    report(
        f"GMRES did not converge: relative residual {worst:.3g} > tol={tol} after {done} Krylov steps "
        f"(restart {m}, {why}); raise max_iter or tol (the floor of {rhs.dtype} may be above it)",
        on_nonconvergence,
    )
    return X.transpose(1, 2).contiguous(), worst


#: Factorisations kept per MDP by :func:`splu` (one per batch position) for reuse.
LU_CACHE = 64
#: Memory the kept factorisations may take together (the newest one is always kept).
LU_CACHE_BYTES = 3 * 2**30
#: Column solves (pairs of triangular solves) allowed with a kept factorisation before a new one
#: is made: preconditioned GMRES gets ``REUSE_SOLVES // C`` steps for ``C`` columns (at least
#: one). About what a factorisation costs (at 10^4 states 18.6 ms against ~1.1 ms per column
#: solve, docs/solvers.md).
REUSE_SOLVES = 20


#: Work done by :func:`splu` since import (diagnostics, e.g. for benchmarks): factorisations made
#: and column solves (a pair of triangular solves for one right-hand side).
counts = {"factorisations": 0, "column_solves": 0}


class _Factor:
    """A SuperLU factorisation of ``A`` or of ``A[q][:, q]`` (then ``q`` is kept), solving for ``A``."""

    def __init__(self, lu, q: np.ndarray | None):
        self.lu, self.q, self.shape = lu, q, lu.shape
        self.nbytes = 12 * int(lu.nnz)  # values and row indices of L + U

    def _solve(self, b: np.ndarray, trans: str) -> np.ndarray:
        # SuperLU's solve of several right-hand sides at once is several times slower than
        # one column at a time (`python -m benchmarks.solvers --only parts`: 28.2 ms against
        # 8.7 ms for 8 columns at 10^4 states).
        counts["column_solves"] += 1 if b.ndim == 1 else b.shape[1]
        if b.ndim == 1 or b.shape[1] == 1:
            return self.lu.solve(b, trans=trans)
        out = np.empty_like(b, order="F")
        for j in range(b.shape[1]):
            out[:, j] = self.lu.solve(np.ascontiguousarray(b[:, j]), trans=trans)
        return out

    def solve(self, b: np.ndarray, trans: str = "N") -> np.ndarray:
        if self.q is None:
            return self._solve(b, trans)
        # B = A[q][:, q] (and B^T = A^T[q][:, q]): A x = b  <=>  B x[q] = b[q].
        x = np.empty_like(b)
        x[self.q] = self._solve(np.asfortranarray(b[self.q]), trans)
        return x


class _Assembly:
    """Index maps that assemble ``A = I - gamma P_pi`` from :func:`policy_matrix_values` (per MDP).

    ``csr``: ``A`` in CSR (rows sorted, the diagonal always stored); with an order ``q``, also the
    CSC structure of ``A[q][:, q]`` and where each of ``A``'s stored entries goes in it, so a
    policy's matrix is two scatters instead of sparse arithmetic, a conversion and a permutation.
    """

    def __init__(self, pat: Pattern, q: np.ndarray | None):
        import scipy.sparse as sp

        S = pat.S
        crow, col = pat.crow.numpy(), pat.col.numpy()
        rows = np.repeat(np.arange(S), np.diff(crow))
        # A's entries: the pattern's (value -gamma P) then the diagonal (value 1), summed.
        r_all = np.concatenate([rows, np.arange(S)])
        c_all = np.concatenate([col, np.arange(S)])
        key = r_all.astype(np.int64) * S + c_all
        uniq, where = np.unique(key, return_inverse=True)  # CSR order of A
        self.S, self.nnz = S, uniq.size
        self.p_slot, self.d_slot = where[: col.size], where[col.size:]
        ar, ac = uniq // S, uniq % S
        self.indptr = np.concatenate([[0], np.bincount(ar, minlength=S).cumsum()]).astype(np.int32)
        self.indices = ac.astype(np.int32)
        self.q = q
        if q is not None:
            inv = np.empty(S, dtype=np.int64)
            inv[q] = np.arange(S)  # A[q][:, q][i, j] = A[q[i], q[j]]: entry (r, c) -> (inv[r], inv[c])
            pr, pc = inv[ar], inv[ac]
            order = np.lexsort((pr, pc))  # CSC: by column, then row
            self.perm_slot = np.empty(uniq.size, dtype=np.int64)
            self.perm_slot[order] = np.arange(uniq.size)
            self.perm_indptr = np.concatenate([[0], np.bincount(pc, minlength=S).cumsum()]).astype(np.int32)
            self.perm_indices = pr[order].astype(np.int32)
        self._sp = sp

    def data(self, vals: np.ndarray, gamma: float) -> np.ndarray:
        """``A``'s stored values in CSR order: ``(nnz_A,)`` for ``vals (nnz,)``, or ``(B, nnz_A)`` for
        ``vals (B, nnz)`` (every policy of a batch in one vectorised scatter)."""
        data = np.zeros(vals.shape[:-1] + (self.nnz,))
        data[..., self.p_slot] = -gamma * vals
        data[..., self.d_slot] += 1.0
        return data

    def block_csr(self, data: np.ndarray):
        """The block-diagonal ``(B S, B S)`` CSR matrix of ``B`` policies' ``A`` (``data (B, nnz_A)``):
        one sparse product applies every run's matrix to its own columns."""
        B = data.shape[0]
        off = (np.arange(B, dtype=np.int64) * self.nnz)[:, None]
        indptr = np.concatenate([(self.indptr[:-1][None].astype(np.int64) + off).reshape(-1), [B * self.nnz]])
        indices = (self.indices[None].astype(np.int64) + (np.arange(B, dtype=np.int64) * self.S)[:, None]).reshape(-1)
        return self._sp.csr_matrix((data.reshape(-1), indices, indptr), shape=(B * self.S, B * self.S))

    def csr(self, data: np.ndarray):
        return self._sp.csr_matrix((data, self.indices, self.indptr), shape=(self.S, self.S))

    def permuted_csc(self, data: np.ndarray):
        out = np.empty_like(data)
        out[self.perm_slot] = data
        return self._sp.csc_matrix((out, self.perm_indices, self.perm_indptr), shape=(self.S, self.S))


def _assembly(mdp: TabularMDP, pat: Pattern) -> _Assembly:
    """The cached :class:`_Assembly` of ``mdp`` (rebuilt once the factorisation order is known)."""
    q = mdp.__dict__.get("_lu_order")
    asm = mdp.__dict__.get("_lu_assembly")
    if asm is None or asm.S != pat.S or (asm.q is None) != (q is None):
        asm = _Assembly(pat, q)
        mdp.__dict__["_lu_assembly"] = asm
    return asm


def _factor(mdp: TabularMDP, spla, asm: _Assembly, data: np.ndarray) -> _Factor:
    """SuperLU factorisation of ``A = I - gamma P_pi`` (``data`` in ``asm``'s CSR order), ordered for its near-symmetric pattern.

    ``A`` is strictly row diagonally dominant (``gamma < 1``), so elimination in the diagonal
    order is stable without pivoting (growth factor at most 2): ``diag_pivot_thresh=0`` keeps
    the fill-reducing order intact. Moves are mostly reversible, so the pattern is nearly
    symmetric and minimum degree on ``A + A^T`` (``SymmetricMode``) orders it well: on a
    100 x 100 grid it halves the fill of the default COLAMD order (3.7e5 against 6.6e5
    entries) and with it the factor and triangular-solve times (docs/solvers.md). Every policy
    of an MDP has the same pattern, so the order is computed once per MDP (by the first
    factorisation) and later matrices are permuted to it and factorised in natural order,
    which skips the ordering (a quarter of the factor time at 10^4 states).
    """
    opts = dict(diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    counts["factorisations"] += 1
    if asm.q is None:
        lu = spla.splu(asm.csr(data).tocsc(), permc_spec="MMD_AT_PLUS_A", **opts)
        mdp.__dict__["_lu_order"] = np.argsort(lu.perm_c)
        # Factorised again the way every later matrix is: a factorisation is then a function of
        # its matrix alone, whichever came first (a resumed run rebuilds kept ones bit for bit).
        asm = _assembly(mdp, pattern(mdp))
    return _Factor(spla.splu(asm.permuted_csc(data), permc_spec="NATURAL", **opts), asm.q)


def _batched_preconditioned_gmres(op, solves, b: np.ndarray, bnorm: np.ndarray, tol: float, max_steps: int):
    """GMRES for ``n`` systems ``A_i x_i = b_i`` at once, each right-preconditioned by its own kept
    factorisation of a nearby matrix, from ``x_i = solve_i(b_i)`` (every column its own Krylov space).

    At a policy close to the factorised one this is iterative refinement (one step per digit
    group); where refinement would stall or diverge (the policy moved too far) the Krylov space
    still converges in a few steps. A system gives up (returns what it has) when its residual
    does not shrink fast enough to reach ``tol`` within ``max_steps`` preconditioned steps, the
    point where a new factorisation is cheaper.

    ``op``: the block-diagonal ``(n S, n S)`` matrix of the ``n`` systems (one sparse product per
    step for all of them); ``solves``: ``n`` functions, ``(S, C) -> (S, C)``, each system's kept
    factorisation; ``b (n, S, C)``, ``bnorm (n, C)``. The triangular solves are per system (each
    its own factorisation); the residuals, the Gram-Schmidt steps and the small least-squares
    problems of all systems and columns are batched array operations. Each system stops (or
    gives up) on its own.

    With several columns a system whose refinement is predicted to fail is found with one solve
    (of the sum of its normalised columns, whose first residual estimates the contraction)
    instead of ``C``.

    Returns ``(x (n, S, C), res (n,))``: each system's solution and worst relative residual.
    """
    n, S, C = b.shape
    tiny = np.finfo(np.float64).tiny

    def apply_op(X: np.ndarray) -> np.ndarray:
        return (op @ X.reshape(n * S, C)).reshape(n, S, C)

    def hopeless(res0: np.ndarray) -> np.ndarray:  # refinement's first residual predicts too many steps
        with np.errstate(divide="ignore", invalid="ignore"):
            steps = np.log(tol / res0) / np.log(res0)
        return (res0 > tol) & ((res0 >= 1) | (steps > max_steps))

    todo = np.ones(n, dtype=bool)
    if C > 1 and max_steps >= 1:
        probe = (b / bnorm[:, None, :]).sum(-1, keepdims=True)  # (n, S, 1)
        xp = np.stack([solves[i](probe[i]) for i in range(n)])
        rp = probe - (op @ xp.reshape(n * S, 1)).reshape(n, S, 1)
        pres = np.linalg.norm(rp[..., 0], axis=1) / np.maximum(np.linalg.norm(probe[..., 0], axis=1), tiny)
        todo = ~hopeless(pres)
    x = np.zeros_like(b)
    for i in np.flatnonzero(todo):
        x[i] = solves[i](np.asfortranarray(b[i]))
    r = b - apply_op(x)
    beta = np.linalg.norm(r, axis=1)  # (n, C)
    res0 = (beta / bnorm).max(1)  # (n,)
    res = np.where(todo, res0, np.inf)
    run = todo & (res0 > tol) & (max_steps >= 1)
    if C > 1:
        run &= ~hopeless(res0)
    if not run.any():
        return x, res
    Vb = np.empty((max_steps + 1, n, S, C))  # every row is written before it is read
    Z = np.zeros((max_steps, n, S, C))  # zero for a system that has stopped: it adds nothing to op @ Z
    H = np.zeros((n, C, max_steps + 1, max_steps))
    Vb[0] = np.where(run[:, None, None], r / np.maximum(beta, tiny)[:, None, :], 0.0)
    ran = run.copy()
    for j in range(max_steps):
        for i in np.flatnonzero(run):
            Z[j, i] = solves[i](np.asfortranarray(Vb[j, i]))
        w = apply_op(Z[j])  # zero for the systems that stopped
        for _ in range(2):  # classical Gram-Schmidt twice
            h = np.einsum("knsc,nsc->nck", Vb[: j + 1], w)  # (n, C, j + 1)
            w = w - np.einsum("knsc,nck->nsc", Vb[: j + 1], h)
            H[:, :, : j + 1, j] += h
        hn = np.linalg.norm(w, axis=1)  # (n, C)
        H[:, :, j + 1, j] = hn
        Vb[j + 1] = w / np.where(hn > tiny, hn, 1.0)[:, None, :]
        k = j + 1
        e1 = np.zeros((n, C, k + 1))
        e1[..., 0] = beta
        Hk = H[:, :, : k + 1, :k]
        y = (np.linalg.pinv(Hk) @ e1[..., None])[..., 0]  # least squares, (n, C, k)
        resid = np.linalg.norm(e1 - (Hk @ y[..., None])[..., 0], axis=-1)  # (n, C)
        new = (resid / bnorm).max(1)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            rate = (new / res0) ** (1.0 / k)
            more = np.log(tol / new) / np.log(np.maximum(rate, tiny))
        ending = run & ((new <= tol) | (j == max_steps - 1) | ~(rate < 1) | (more > max_steps - k))
        for i in np.flatnonzero(ending):
            x[i] += np.einsum("ksc,ck->sc", Z[:k, i], y[i])
        run &= ~ending
        if not run.any():
            break
    true = (np.linalg.norm(b - apply_op(x), axis=1) / bnorm).max(1)  # the true residual
    return x, np.where(ran, true, res)


def splu(
    mdp: TabularMDP, values: Tensor, rhs: Tensor, *, transposed: bool = False, tol: float = 0.0
) -> Tensor:
    """Sparse direct solve with ``scipy.sparse.linalg.splu`` (CPU), with factorisations reused.

    The factorisation of ``I - gamma P_pi`` is the cost; its triangular solves are cheap. So the
    last factorisation at each batch position is kept on the MDP, and a later policy is first
    solved by iterative refinement with it (``x += LU^{-1} (rhs - A x)``, ``A`` the new matrix):
    soft policy iteration's successive policies, the final policy's feature expectations and the
    implicit backward, and a learner's consecutive steps, are close, so that takes a few
    triangular solves. A new factorisation is made when the residual stops shrinking fast
    (by 2x per step), or its rate predicts more than :data:`MAX_REFINE` steps to ``tol``; ``tol = 0`` always
    factorises afresh. The result always meets ``tol`` (relative 2-norm residual per column).
    All positions of the batch are assembled in one scatter, and those with a kept factorisation
    are solved together (:func:`_batched_preconditioned_gmres`); the rest are factorised one by one.

    Args:
        values: ``(B, nnz)`` from :func:`policy_matrix_values`; ``rhs``: ``(B, S, C)``.

    Returns:
        ``X (B, S, C)``.
    """
    import scipy.sparse.linalg as spla

    if rhs.device.type != "cpu":
        raise ValueError(f"method='splu': runs on CPU tensors only, got device {rhs.device}; use 'gmres'")
    pat = pattern(mdp)
    S = pat.S
    vals = values.detach().to(torch.float64).numpy()
    b = rhs.detach().to(torch.float64).numpy()
    out = np.empty_like(b)
    cache = mdp.__dict__.setdefault("_lu_cache", {})
    trans = "T" if transposed else "N"
    asm = _assembly(mdp, pat)
    data = asm.data(vals, mdp.gamma)  # (B, nnz_A): every policy's matrix in one scatter
    bnorm = np.maximum(np.linalg.norm(b, axis=1), np.finfo(np.float64).tiny)  # (B, C)
    solved = np.zeros(vals.shape[0], dtype=bool)
    # The positions with a kept factorisation: preconditioned GMRES for all of them at once.
    reuse = [i for i in range(vals.shape[0]) if tol > 0 and i in cache and cache[i].shape == (S, S)]
    if reuse:
        op = asm.block_csr(data[reuse])
        solves = [(lambda v, lu=cache[i]: lu.solve(v, trans=trans)) for i in reuse]
        x, res = _batched_preconditioned_gmres(op.T if transposed else op, solves, b[reuse], bnorm[reuse], tol,
                                               max(1, REUSE_SOLVES // b.shape[2]))
        for k, i in enumerate(reuse):
            if res[k] <= tol:
                out[i], solved[i] = x[k], True
    for i in map(int, np.flatnonzero(~solved)):  # one factorisation per policy is the unit of work
        lu = _factor(mdp, spla, asm, data[i])
        cache.pop(i, None)
        # Bound what is kept by count and by memory (10^6 grid states: ~1 GB a factorisation).
        while cache and (len(cache) >= LU_CACHE or sum(f.nbytes for f in cache.values()) + lu.nbytes > LU_CACHE_BYTES):
            cache.pop(next(iter(cache)))
        cache[i] = lu
        out[i] = lu.solve(np.asfortranarray(b[i]), trans=trans)  # SuperLU solves column-major in place
    return torch.from_numpy(out).to(dtype=rhs.dtype)


def _solve(mdp, policy, rhs, transposed, method, tol, max_iter, x0, on_nonconvergence):
    """``(B, S, C)`` solution for ``policy (B, S, A)``, ``rhs (B, S, C)``, by ``method``."""
    values = policy_matrix_values(mdp, policy)
    if method == "splu":
        return splu(mdp, values, rhs, transposed=transposed, tol=tol)
    return gmres(mdp, values, rhs, transposed=transposed, x0=x0, tol=tol, max_iter=max_iter,
                 on_nonconvergence=on_nonconvergence)[0]


class _PolicySolve(torch.autograd.Function):
    """``X = (I - gamma P_pi)^{-1} rhs`` (or ``^{-T}``) with the adjoint backward by the same method."""

    @staticmethod
    def forward(ctx, policy, rhs, mdp, transposed, method, tol, max_iter, x0, on_nonconvergence):
        X = _solve(mdp, policy, rhs, transposed, method, tol, max_iter, x0, on_nonconvergence)
        ctx.mdp, ctx.transposed, ctx.method, ctx.tol, ctx.max_iter = mdp, transposed, method, tol, max_iter
        ctx.on_nonconvergence = on_nonconvergence
        ctx.save_for_backward(policy, X)
        return X

    @staticmethod
    def backward(ctx, G):
        policy, X = ctx.saved_tensors
        mdp = ctx.mdp
        U = _solve(mdp, policy, G.contiguous(), not ctx.transposed, ctx.method, ctx.tol, ctx.max_iter, None,
                   ctx.on_nonconvergence)
        grad_pi = None
        if ctx.needs_input_grad[0]:
            # Forward: dL/dP[s, s'] = gamma sum_k U[s, k] X[s', k]; transposed: gamma sum_k X[s, k] U[s', k].
            left, right = (X, U) if ctx.transposed else (U, X)
            nxt = mdp.expect_next(right.transpose(1, 2))  # (B, C, S, A)
            grad_pi = mdp.gamma * (left.transpose(1, 2).unsqueeze(-1) * nxt).sum(1) * mdp.nonterminal[:, None]
        return grad_pi, U, None, None, None, None, None, None, None


def policy_solve(
    mdp: TabularMDP,
    policy: Tensor,
    rhs: Tensor,
    *,
    transposed: bool = False,
    method: str = "gmres",
    tol: float = 1e-12,
    max_iter: int = 5000,
    x0: Tensor | None = None,
    on_nonconvergence: str = "raise",
) -> Tensor:
    """Differentiable ``X = (I - gamma P_pi)^{-1} rhs`` (``transposed``: ``(I - gamma P_pi^T)^{-1}``).

    Args:
        policy: ``(B, S, A)``; rhs and x0: ``(B, S, C)``; method: ``"gmres"`` or ``"splu"``.

    Returns:
        ``(B, S, C)``.
    """
    if method not in ("gmres", "splu"):
        raise ValueError(f"method: expected 'gmres' or 'splu', got {method!r}")
    if x0 is not None:
        x0 = x0.detach()
    return _PolicySolve.apply(policy, rhs.contiguous(), mdp, transposed, method, float(tol), int(max_iter), x0,
                              on_nonconvergence)



class KeptFactors:
    """Factorisations of ``A_r = I - gamma P_pi_r`` for ``R`` policies (one per run), kept so that the
    systems of nearby policies are solved with them: exactly for the policy factorised, and as the
    preconditioner of a nearby one (:func:`torch_aitl.planning.soft_value_iteration`'s ``factors``).

    ``method``: ``"dense"`` (``torch.linalg.lu_factor``, ``(R, S, S)`` factors) or ``"splu"`` (one
    SuperLU factorisation per run, CPU; the order of :func:`splu`'s factorisations). The policies
    factorised are kept (:attr:`policy`, ``(R, S, A)``): factorising them again gives the same
    numbers, so a checkpoint carries them and not the factors.
    """

    METHODS = ("dense", "splu")

    def __init__(self, mdp: TabularMDP, method: str, policy: Tensor):
        if method not in self.METHODS:
            raise ValueError(f"method: expected one of {self.METHODS} for kept factorisations, got {method!r}")
        if policy.dim() != 3 or tuple(policy.shape[1:]) != (mdp.num_states, mdp.num_actions):
            raise ValueError(f"policy: expected (R, S, A) with (S, A) = ({mdp.num_states}, {mdp.num_actions}), "
                             f"got {tuple(policy.shape)}")
        self.mdp, self.method = mdp, method
        self.lu = None if method == "dense" else [None] * policy.shape[0]
        self.refactor(None, policy)

    @property
    def runs(self) -> int:
        return self.policy.shape[0]

    def refactor(self, idx: Tensor | None, policy: Tensor) -> None:
        """Factorise ``I - gamma P_pi`` afresh for the runs ``idx (n,)`` (``None``: all) at ``policy (n, S, A)``."""
        mdp = self.mdp
        policy = policy.detach()
        if idx is None:
            self.policy = policy.clone()
        else:
            self.policy[idx] = policy
        if self.method == "dense":
            eye = torch.eye(mdp.num_states, dtype=policy.dtype, device=policy.device)
            lu, piv = torch.linalg.lu_factor(eye - mdp.gamma * mdp.policy_matrix(policy))
            if idx is None:
                self.lu, self.piv = lu, piv
            else:
                self.lu[idx], self.piv[idx] = lu, piv
            return
        import scipy.sparse.linalg as spla

        asm = _assembly(mdp, pattern(mdp))
        data = asm.data(policy_matrix_values(mdp, policy).to(torch.float64).cpu().numpy(), mdp.gamma)
        rows = range(self.runs) if idx is None else idx.tolist()
        for k, i in enumerate(rows):
            self.lu[i] = _factor(mdp, spla, asm, data[k])

    def solve(self, idx: Tensor | None, B: Tensor) -> Tensor:
        """``A_r^{-1} B_r`` with each run's kept factorisation, for the runs ``idx (n,)`` (``None``: all)
        and ``B (n, S, C)``. Returns ``(n, S, C)``."""
        if self.method == "dense":
            if idx is None or idx.numel() == self.runs:
                return torch.linalg.lu_solve(self.lu, self.piv, B)
            if 4 * idx.numel() <= self.runs:  # a few runs: gather their factors
                return torch.linalg.lu_solve(self.lu[idx].transpose(-1, -2).contiguous().transpose(-1, -2),
                                             self.piv[idx], B)
            # Many: solving every run is cheaper than gathering their factors (a copy of each).
            full = B.new_zeros(self.runs, *B.shape[1:])
            full[idx] = B
            return torch.linalg.lu_solve(self.lu, self.piv, full)[idx]
        b = B.detach().to(torch.float64).cpu().numpy()
        rows = range(self.runs) if idx is None else idx.tolist()
        out = np.stack([self.lu[i].solve(np.asfortranarray(b[k])) for k, i in enumerate(rows)])
        return torch.from_numpy(out).to(dtype=B.dtype, device=B.device)

    def rows(self, lo: int, hi: int) -> "KeptFactors":
        """The factorisations of runs ``lo .. hi - 1`` (dense: views of this one's)."""
        out = object.__new__(KeptFactors)
        out.mdp, out.method, out.policy = self.mdp, self.method, self.policy[lo:hi]
        if self.method == "dense":
            out.lu, out.piv = self.lu[lo:hi], self.piv[lo:hi]
        else:
            out.lu = self.lu[lo:hi]
        return out

    @staticmethod
    def cat(parts: list["KeptFactors"]) -> "KeptFactors":
        """The factorisations of several groups of runs, in order (one object for a batched solve)."""
        if len(parts) == 1:
            return parts[0]
        first = parts[0]
        if any(p.method != first.method or p.mdp is not first.mdp for p in parts):
            raise ValueError("KeptFactors.cat: expected parts of one MDP and method")
        out = object.__new__(KeptFactors)
        out.mdp, out.method = first.mdp, first.method
        out.policy = torch.cat([p.policy for p in parts])
        if first.method == "dense":
            out.lu, out.piv = torch.cat([p.lu for p in parts]), torch.cat([p.piv for p in parts])
        else:
            out.lu = [f for p in parts for f in p.lu]
        return out


#: Chord steps (one backup and one pair of triangular solves each) that a run of
#: :func:`torch_aitl.planning.soft_value_iteration` with kept ``factors`` may be predicted to
#: need before it is factorised afresh (then a few Newton steps end it): the steps run in lockstep
#: over the batch, each with a fixed overhead, so a slow run holds up every other (measured,
#: docs/solvers.md, *The solver policy*).
CHORD_STEPS = 6


def refactor_pays(res: Tensor, prev: Tensor, target: float) -> Tensor:
    """``(B,)`` bool: the runs of a chord iteration whose residual, gone from ``prev (B,)`` to
    ``res (B,)`` in one step, rose or is predicted to need more than :data:`CHORD_STEPS` further
    steps at that rate to reach ``target``: a fresh factorisation (Newton) is then cheaper."""
    rate = res / prev
    steps = torch.log(torch.as_tensor(target, dtype=res.dtype) / res) / torch.log(rate.clamp_max(1 - 1e-12))
    return ~(rate < 1) | (steps.clamp_min(0) > CHORD_STEPS)
