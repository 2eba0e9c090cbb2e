"""The linear solvers of a fixed policy (torch_aitl.linsolve, reached through evaluation's
``method=``) against dense LU on MDPs with cycles: forward and transposed systems, batches,
warm starts, the adjoint backward (gradcheck) and the convergence report."""

import pytest
import torch
from conftest import random_mdp

from torch_aitl import ConvergenceError, TabularMDP
from torch_aitl import linsolve
from torch_aitl.envs.gridworld import make_gridworld
from torch_aitl.evaluation import METHODS, choose_method, solve_forward, solve_transposed

SPARSE = ["gmres", "splu"]


def mdps():
    grid = make_gridworld(6, gamma=0.99, goals=[(0, 0)], walls=[(2, 2), (2, 3)], seed=1).mdp
    return {"grid": grid, "dense": random_mdp(S=9, gamma=0.99, terminal=(4,), seed=3, thin=0.1),
            "sparse": random_mdp(S=9, gamma=0.99, seed=5, sparse=True)}


def rel_err(x, ref):
    return float((x - ref).abs().max() / ref.abs().max())


def test_pattern_values_are_the_policy_matrix():
    for mdp in mdps().values():
        pi = torch.softmax(torch.randn(2, mdp.num_states, mdp.num_actions), -1)
        vals = linsolve.policy_matrix_values(mdp, pi)
        pat = linsolve.pattern(mdp)
        for b in range(2):
            P = torch.sparse_csr_tensor(pat.crow, pat.col, vals[b], (mdp.num_states,) * 2).to_dense()
            torch.testing.assert_close(P, mdp.policy_matrix(pi[b]), rtol=0, atol=1e-15)


@pytest.mark.parametrize("method", SPARSE + ["iterative"])
@pytest.mark.parametrize("name", ["grid", "dense", "sparse"])
def test_every_method_matches_dense_lu_on_cyclic_mdps(method, name):
    mdp = mdps()[name]
    g = torch.Generator().manual_seed(7)
    S, A = mdp.num_states, mdp.num_actions
    pi = torch.softmax(3 * torch.randn(3, S, A, generator=g), -1)
    rhs = torch.randn(S, 4, generator=g)
    tol = 1e-14 if method == "iterative" else None
    assert rel_err(solve_forward(mdp, pi, rhs, method=method, tol=tol), solve_forward(mdp, pi, rhs, method="dense")) < 1e-10
    b = torch.rand(3, S, generator=g)
    assert rel_err(solve_transposed(mdp, pi, b, method=method, tol=tol),
                   solve_transposed(mdp, pi, b, method="dense")) < 1e-10


@pytest.mark.parametrize("method", SPARSE)
def test_batched_solves_equal_one_at_a_time(method):
    mdp = mdps()["grid"]
    g = torch.Generator().manual_seed(8)
    pi = torch.softmax(torch.randn(2, 3, mdp.num_states, 5, generator=g), -1)
    rhs = torch.randn(2, 3, mdp.num_states, 2, generator=g)
    X = solve_forward(mdp, pi, rhs, method=method)
    assert X.shape == rhs.shape
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(X[i, j], solve_forward(mdp, pi[i, j], rhs[i, j], method=method),
                                       rtol=0, atol=1e-11)


def test_gmres_warm_start_and_residual():
    mdp = mdps()["grid"]
    g = torch.Generator().manual_seed(9)
    pi = torch.softmax(torch.randn(1, mdp.num_states, 5, generator=g), -1)
    vals = linsolve.policy_matrix_values(mdp, pi)
    rhs = torch.randn(1, mdp.num_states, 3, generator=g)
    X, res = linsolve.gmres(mdp, vals, rhs, tol=1e-13)
    assert res <= 1e-13
    A = torch.eye(mdp.num_states) - mdp.gamma * mdp.policy_matrix(pi[0])
    assert float((A @ X[0] - rhs[0]).norm(dim=0).max() / rhs[0].norm(dim=0).min()) < 1e-12
    # From the solution itself nothing is left to do: no Krylov step runs.
    X2, res2 = linsolve.gmres(mdp, vals, rhs, x0=X, tol=1e-12, max_iter=0, on_nonconvergence="raise")
    assert res2 <= 1e-12 and torch.equal(X2, X)


def test_gmres_nonconvergence_names_the_residual():
    mdp = make_gridworld(12, gamma=0.999).mdp
    pi = torch.full((mdp.num_states, 5), 0.2)
    with pytest.raises(ConvergenceError, match=r"relative residual [0-9.e-]+ > tol=1e-12 after 2 Krylov steps \(restart 2, max_iter=2\)"):
        solve_forward(mdp, pi, mdp.features_masked, method="gmres", max_iter=2)
    with pytest.warns(RuntimeWarning, match="GMRES did not converge"):
        solve_forward(mdp, pi, mdp.features_masked, method="gmres", max_iter=2, on_nonconvergence="warn")


@pytest.mark.parametrize("method", SPARSE)
@pytest.mark.parametrize("transposed", [False, True])
def test_gradcheck_through_the_sparse_solvers(method, transposed):
    mdp = random_mdp(S=5, A=2, gamma=0.99, terminal=(1,), seed=11, sparse=True)
    g = torch.Generator().manual_seed(12)
    logits = torch.randn(2, 5, 2, generator=g).requires_grad_()
    if transposed:
        rhs = torch.rand(2, 5, generator=g).requires_grad_()
        f = lambda lg, b: solve_transposed(mdp, torch.softmax(lg, -1), b, method=method, tol=1e-14)
    else:
        rhs = torch.randn(5, 2, generator=g).requires_grad_()
        f = lambda lg, b: solve_forward(mdp, torch.softmax(lg, -1), b, method=method, tol=1e-14)
    assert torch.autograd.gradcheck(f, (logits, rhs))


def test_auto_choice_and_names():
    grid = make_gridworld(40).mdp
    assert choose_method(grid) in ("splu", "gmres", "dense") and grid.depth is None
    assert choose_method(make_gridworld(4).mdp) == "dense"
    assert choose_method(grid, "neumann") == "iterative"
    for m in METHODS:
        choose_method(grid, m)
    with pytest.raises(ValueError, match="method: expected one of"):
        choose_method(grid, "lu")


def test_splu_refuses_non_cpu_tensors_by_name():
    mdp = mdps()["grid"]
    vals = linsolve.policy_matrix_values(mdp, torch.full((1, mdp.num_states, 5), 0.2))
    with pytest.raises(ValueError, match="CPU tensors only"):
        linsolve.splu(mdp, vals, torch.zeros(1, mdp.num_states, 1, device="meta"))


def test_splu_reuses_a_kept_factorisation_only_when_it_meets_the_tolerance():
    mdp = make_gridworld(7, gamma=0.99, seed=3).mdp
    g = torch.Generator().manual_seed(13)
    logits = torch.randn(1, mdp.num_states, 5, generator=g)
    rhs = torch.randn(1, mdp.num_states, 2, generator=g)
    exact = lambda pi: solve_forward(mdp, pi, rhs, method="dense")
    for step in (1e-3, 1.0, 30.0):  # a nearby policy (refinement), a far one, a very far one (refactor)
        mdp.__dict__.pop("_lu_cache", None)
        linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, torch.softmax(logits, -1)), rhs, tol=1e-12)
        kept = mdp.__dict__["_lu_cache"][0]
        pi = torch.softmax(logits + step * torch.randn(logits.shape, generator=g), -1)
        X = linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, pi), rhs, tol=1e-12)
        assert rel_err(X, exact(pi)) < 1e-10
        assert (mdp.__dict__["_lu_cache"][0] is kept) == (step < 0.1)


@pytest.mark.parametrize("gamma", [0.99, 0.999])
def test_gmres_in_float32_meets_its_default_tolerance_and_stops_at_its_floor(gamma):
    mdp = make_gridworld(10, gamma=gamma, dtype=torch.float32).mdp
    pi = torch.softmax(torch.randn(mdp.num_states, 5, generator=torch.Generator().manual_seed(14)), -1).float()
    X = solve_forward(mdp, pi, mdp.features_masked, method="gmres")
    ref = solve_forward(mdp.to(torch.float64), pi.double(), mdp.features_masked.double(), method="dense")
    assert X.dtype == torch.float32 and rel_err(X.double(), ref) < 1e-5
    with pytest.raises(ConvergenceError, match="stalled"):  # below float64's floor: stops early
        solve_forward(mdp, pi, mdp.features_masked, method="gmres", tol=1e-30)


def test_splu_factorisations_after_the_first_reuse_its_order_and_stay_exact():
    mdp = make_gridworld(8, gamma=0.999, goals=[(0, 0)], walls=[(3, 3), (3, 4)], seed=4).mdp
    g = torch.Generator().manual_seed(21)
    S = mdp.num_states
    pi = torch.softmax(4 * torch.randn(4, S, 5, generator=g), -1)  # far apart: each one factorised
    rhs = torch.randn(4, S, 3, generator=g)
    vals = linsolve.policy_matrix_values(mdp, pi)
    for transposed in (False, True):
        mdp.__dict__.pop("_lu_order", None)
        X = linsolve.splu(mdp, vals, rhs, transposed=transposed)
        assert mdp.__dict__["_lu_order"].shape == (S,)  # found by the first, used by the three others
        for b in range(4):
            A = torch.eye(S, dtype=pi.dtype) - mdp.gamma * mdp.policy_matrix(pi[b])
            ref = torch.linalg.solve(A.T if transposed else A, rhs[b])
            assert rel_err(X[b], ref) < 1e-12


def test_kept_factorisation_preconditions_gmres_in_fewer_solves_than_refinement():
    import math

    import numpy as np

    mdp = make_gridworld(7, gamma=0.99, seed=3).mdp
    g = torch.Generator().manual_seed(13)
    logits = torch.randn(1, mdp.num_states, 5, generator=g)
    rhs = torch.randn(1, mdp.num_states, 1, generator=g)
    linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, torch.softmax(logits, -1)), rhs, tol=1e-12)
    kept = mdp.__dict__["_lu_cache"][0]
    pi = torch.softmax(logits + 0.5 * torch.randn(logits.shape, generator=torch.Generator().manual_seed(50)), -1)
    A = torch.eye(mdp.num_states, dtype=pi.dtype) - mdp.gamma * mdp.policy_matrix(pi[0])
    # Refinement with the kept factorisation shrinks the residual by ~2x a step: 1e-6 would take ~20.
    b = rhs[0].numpy()
    r1 = b - A.numpy() @ kept.solve(np.asfortranarray(b))
    r2 = r1 - A.numpy() @ kept.solve(np.asfortranarray(r1))
    rate = np.linalg.norm(r2) / np.linalg.norm(r1)
    assert rate > 0.45
    solves = []
    inner = kept._solve
    kept._solve = lambda v, trans: solves.append(1) or inner(v, trans)
    # GMRES preconditioned by it meets the tolerance in far fewer solves, without a new factorisation.
    X = linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, pi), rhs, tol=1e-6)
    assert mdp.__dict__["_lu_cache"][0] is kept
    assert len(solves) < 0.75 * math.log(1e-6) / math.log(rate)
    assert float(torch.linalg.vector_norm(rhs[0] - A @ X[0]) / torch.linalg.vector_norm(rhs[0])) <= 1e-6
    # A tolerance it cannot reach within REUSE_SOLVES column solves: a new factorisation, exact.
    X = linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, pi), rhs, tol=1e-12)
    assert mdp.__dict__["_lu_cache"][0] is not kept
    assert rel_err(X[0], torch.linalg.solve(A, rhs[0])) < 1e-12


@pytest.mark.parametrize("ordered", [False, True])
def test_assembled_matrix_is_i_minus_gamma_p_pi(ordered):
    import numpy as np

    mdp = make_gridworld(6, gamma=0.95, goals=[(0, 0)], walls=[(2, 2), (2, 3)], seed=1).mdp
    S = mdp.num_states
    pi = torch.softmax(torch.randn(S, 5, generator=torch.Generator().manual_seed(22)), -1)
    want = (torch.eye(S, dtype=pi.dtype) - mdp.gamma * mdp.policy_matrix(pi)).numpy()
    mdp.__dict__.pop("_lu_order", None)
    if ordered:  # the first factorisation finds the order; later matrices are assembled permuted
        linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, pi[None]), torch.ones(1, S, 1))
    asm = linsolve._assembly(mdp, linsolve.pattern(mdp))
    data = asm.data(linsolve.policy_matrix_values(mdp, pi[None])[0].numpy(), mdp.gamma)
    np.testing.assert_array_equal(asm.csr(data).toarray(), want)
    if ordered:
        q = mdp.__dict__["_lu_order"]
        assert sorted(q.tolist()) == list(range(S)) and asm.q is q
        np.testing.assert_array_equal(asm.permuted_csc(data).toarray(), want[q][:, q])
    else:
        assert asm.q is None


def test_factor_solves_column_by_column_as_one_block():
    import numpy as np

    mdp = make_gridworld(6, gamma=0.99, seed=2).mdp
    S = mdp.num_states
    pi = torch.softmax(torch.randn(1, S, 5, generator=torch.Generator().manual_seed(23)), -1)
    linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, pi), torch.ones(1, S, 1))
    lu = mdp.__dict__["_lu_cache"][0]
    B = np.asfortranarray(np.random.default_rng(0).standard_normal((S, 5)))
    for trans in ("N", "T"):
        block = lu.lu.solve(B[lu.q] if lu.q is not None else B, trans=trans)
        cols = lu._solve(np.asfortranarray(B[lu.q] if lu.q is not None else B), trans)
        np.testing.assert_allclose(cols, block, rtol=1e-13, atol=1e-13)


def test_batched_assembly_equals_the_per_policy_one():
    import numpy as np
    import scipy.sparse as sp

    mdp = make_gridworld(6, gamma=0.95, goals=[(0, 0)], walls=[(2, 2), (2, 3)], seed=1).mdp
    S = mdp.num_states
    pi = torch.softmax(torch.randn(3, S, 5, generator=torch.Generator().manual_seed(31)), -1)
    vals = linsolve.policy_matrix_values(mdp, pi).numpy()
    asm = linsolve._assembly(mdp, linsolve.pattern(mdp))
    data = asm.data(vals, mdp.gamma)
    assert data.shape == (3, asm.nnz)
    for b in range(3):
        np.testing.assert_array_equal(data[b], asm.data(vals[b], mdp.gamma))
    block = asm.block_csr(data)
    want = sp.block_diag([asm.csr(data[b]) for b in range(3)]).toarray()
    np.testing.assert_array_equal(block.toarray(), want)


def _kept_factors(mdp, pi):
    """One fresh factorisation per policy of ``pi (B, S, A)``, as :func:`linsolve.splu` keeps them."""
    mdp.__dict__.pop("_lu_cache", None)
    linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, pi), torch.ones(pi.shape[0], mdp.num_states, 1))
    cache = mdp.__dict__["_lu_cache"]
    return [cache[b] for b in range(pi.shape[0])]


@pytest.mark.parametrize("C", [1, 3])
@pytest.mark.parametrize("transposed", [False, True])
def test_batched_kept_factorisation_solves_equal_the_per_system_ones(C, transposed):
    import numpy as np

    mdp = make_gridworld(7, gamma=0.99, seed=3).mdp
    S = mdp.num_states
    g = torch.Generator().manual_seed(32)
    logits = torch.randn(4, S, 5, generator=g)
    factors = _kept_factors(mdp, torch.softmax(logits, -1))
    # Nearby policies (refinement converges), a farther one and a far one (gives up: refactorise).
    steps = torch.tensor([1e-4, 1e-2, 0.3, 30.0])[:, None, None]
    pi = torch.softmax(logits + steps * torch.randn(logits.shape, generator=g), -1)
    asm = linsolve._assembly(mdp, linsolve.pattern(mdp))
    data = asm.data(linsolve.policy_matrix_values(mdp, pi).numpy(), mdp.gamma)
    b = np.random.default_rng(1).standard_normal((4, S, C))
    bnorm = np.linalg.norm(b, axis=1)
    trans = "T" if transposed else "N"
    solves = [(lambda v, lu=lu: lu.solve(v, trans=trans)) for lu in factors]
    op = asm.block_csr(data)
    tol, max_steps = 1e-12, max(1, linsolve.REUSE_SOLVES // C)
    x, res = linsolve._batched_preconditioned_gmres(op.T if transposed else op, solves, b, bnorm, tol, max_steps)
    met = res <= tol
    assert met[0] and not met[3]  # a nearby one is solved, the far one is left to a factorisation
    for i in range(4):  # each system alone: the same decisions and solutions as in the batch
        A = asm.csr(data[i])
        A = A.T if transposed else A
        one = asm.block_csr(data[i:i + 1])
        xi, ri = linsolve._batched_preconditioned_gmres(one.T if transposed else one, solves[i:i + 1], b[i:i + 1],
                                                        bnorm[i:i + 1], tol, max_steps)
        xi = xi[0]
        assert (ri[0] <= tol) == met[i]
        if met[i]:
            ref = np.linalg.solve(A.toarray(), b[i])
            np.testing.assert_allclose(x[i], ref, rtol=0, atol=1e-10 * np.abs(ref).max())
            np.testing.assert_allclose(x[i], xi, rtol=0, atol=1e-10 * np.abs(ref).max())
            assert res[i] == pytest.approx(np.linalg.norm(b[i] - A @ x[i], axis=0).max() / bnorm[i].max(), rel=1.0)


def test_splu_batch_reuses_where_it_can_and_refactorises_the_rest_exactly():
    mdp = make_gridworld(7, gamma=0.99, seed=3).mdp
    S = mdp.num_states
    g = torch.Generator().manual_seed(33)
    logits = torch.randn(3, S, 5, generator=g)
    kept = _kept_factors(mdp, torch.softmax(logits, -1))
    steps = torch.tensor([1e-5, 30.0, 1e-5])[:, None, None]
    pi = torch.softmax(logits + steps * torch.randn(logits.shape, generator=g), -1)
    rhs = torch.randn(3, S, 4, generator=g, dtype=pi.dtype)
    A = torch.eye(S, dtype=pi.dtype) - mdp.gamma * mdp.policy_matrix(pi)  # (3, S, S)
    for transposed in (False, True):
        X = linsolve.splu(mdp, linsolve.policy_matrix_values(mdp, pi), rhs, transposed=transposed, tol=1e-12)
        assert rel_err(X, torch.linalg.solve(A.transpose(1, 2) if transposed else A, rhs)) < 1e-10
        if not transposed:  # the nearby policies reused their factorisations, the far one got its own
            cache = mdp.__dict__["_lu_cache"]
            assert cache[0] is kept[0] and cache[2] is kept[2] and cache[1] is not kept[1]
