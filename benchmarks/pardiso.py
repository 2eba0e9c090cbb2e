"""Is MKL PARDISO faster than SuperLU for policy evaluation here? ``python -m benchmarks.pardiso [n ...]``.

Not a dependency: run it in a separate environment, ``python -m venv /tmp/pv && /tmp/pv/bin/pip
install numpy scipy pypardiso`` (MKL is about 1 GB), then ``/tmp/pv/bin/python -m benchmarks.pardiso``.
It needs neither torch nor torch-aitl.

The matrix is ``A = I - gamma P_pi`` of an n x n gridworld with cycles (5 moves, each as intended
w.p. 0.8 and staying otherwise, a random softmax-like policy, gamma 0.99), the system every
Newton step and feature-expectation solve of ``torch_aitl.linsolve`` factorises. For each solver:
the median over repeats of one factorisation and of solving 9 columns (d = 8 features and the
value), and the largest residual. SuperLU as ``linsolve`` calls it (minimum degree on
``A + A^T``, no pivoting; with the order found each time, so an upper bound on linsolve's, which
reuses it); PARDISO through ``pypardiso`` (its ``factorize`` includes the analysis phase).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def gridworld_matrix(n: int, gamma: float = 0.99, seed: int = 0):
    """``A = I - gamma P_pi`` (CSR) of an n x n grid with 5 moves (stay, N, S, E, W), slip 0.2 to stay."""
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    S = n * n
    r, c = np.divmod(np.arange(S), n)
    pi = rng.dirichlet(np.ones(5), size=S)  # (S, 5)
    rows, cols, vals = [], [], []
    for a, (dr, dc) in enumerate([(0, 0), (-1, 0), (1, 0), (0, 1), (0, -1)]):
        nxt = np.clip(r + dr, 0, n - 1) * n + np.clip(c + dc, 0, n - 1)
        rows += [np.arange(S), np.arange(S)]
        cols += [nxt, np.arange(S)]
        vals += [0.8 * pi[:, a], 0.2 * pi[:, a]]
    P = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(S, S))
    return (sp.identity(S, format="csr") - gamma * P).tocsr()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sizes", nargs="*", type=int, default=[100, 300], help="grid sides")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    try:
        import pypardiso
    except ImportError:
        raise SystemExit("benchmarks.pardiso needs pypardiso (and MKL), not a dependency of torch-aitl: "
                         "python -m venv /tmp/pv && /tmp/pv/bin/pip install numpy scipy pypardiso") from None
    import scipy.sparse.linalg as spla

    print("| n x n (S) | solver | factorisation | 9 columns solved | residual |")
    print("|---|---|---|---|---|")
    for n in args.sizes:
        A = gridworld_matrix(n)
        B = np.random.default_rng(1).random((A.shape[0], 9))

        def superlu():
            t0 = time.perf_counter()
            lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options=dict(SymmetricMode=True))
            t1 = time.perf_counter()
            X = np.column_stack([lu.solve(np.ascontiguousarray(B[:, j])) for j in range(B.shape[1])])
            return t1 - t0, time.perf_counter() - t1, float(np.abs(A @ X - B).max())

        solver = pypardiso.PyPardisoSolver()

        def pardiso():
            t0 = time.perf_counter()
            solver.factorize(A)
            t1 = time.perf_counter()
            X = solver.solve(A, B)
            return t1 - t0, time.perf_counter() - t1, float(np.abs(A @ X - B).max())

        for name, run in (("SuperLU (scipy)", superlu), ("PARDISO (pypardiso)", pardiso)):
            times = [run() for _ in range(args.repeats)]
            f = 1000 * statistics.median(t[0] for t in times)
            s = 1000 * statistics.median(t[1] for t in times)
            print(f"| {n} x {n} ({n * n:,}) | {name} | {f:.1f} ms | {s:.1f} ms | {max(t[2] for t in times):.0e} |")


if __name__ == "__main__":
    main()
