"""Soft and hard value iteration against slow references written with Python loops."""

import math

import pytest
import torch

from conftest import random_mdp

from torch_aitl import ConvergenceError, TabularMDP, soft_value_iteration, value_iteration


def dag_mdp(S=7, A=3, seed=0, sparse=False, deterministic=False):
    """Moves only go to higher states and the last state is terminal: every trajectory ends."""
    g = torch.Generator().manual_seed(seed)
    T = torch.zeros(S, A, S)
    for s in range(S - 1):
        for a in range(A):
            if deterministic:
                T[s, a, int(torch.randint(s + 1, S, (1,), generator=g))] = 1.0
            else:
                T[s, a, s + 1:] = torch.rand(S - 1 - s, generator=g)
    T[S - 1, :, S - 1] = 1.0
    T = T / T.sum(-1, keepdim=True)
    term = torch.arange(S) == S - 1
    phi = torch.randn(S, 2, generator=g)
    if not sparse:
        return TabularMDP(T, phi, 0.9, torch.ones(S) / S, term)
    return TabularMDP(None, phi, 0.9, torch.ones(S) / S, term, next_states=torch.arange(S).expand(S, A, S),
                      next_probs=T)


def reference_soft_vi(mdp, r_sa, *, hard=False, iters=None):
    """Soft (or hard) value iteration with plain Python loops over s, a, s'.

    ``r_sa[s][a]`` is the state-action reward; terminal states have value 0 and no reward.
    Returns ``V[s]``, ``Q[s][a]`` and ``pi[s][a]`` as nested lists.
    """
    S, A = mdp.num_states, mdp.num_actions
    T = mdp.dense_transitions().tolist()
    term = mdp.terminal.tolist()
    g = mdp.gamma
    iters = iters or int(math.log(1e-15) / math.log(g)) + 50

    def backup(V):
        Q = [[0.0 if term[s] else r_sa[s][a] for a in range(A)] for s in range(S)]
        for s in range(S):
            for a in range(A):
                Q[s][a] += g * sum(T[s][a][t] * V[t] for t in range(S))
        return Q

    V = [0.0] * S
    for _ in range(iters):
        Q = backup(V)
        for s in range(S):
            if term[s]:
                V[s] = 0.0
            elif hard:
                V[s] = max(Q[s])
            else:
                m = max(Q[s])
                V[s] = m + math.log(sum(math.exp(q - m) for q in Q[s]))
    Q = backup(V)
    if hard:
        pi = []
        for s in range(S):
            best = [a for a in range(A) if Q[s][a] >= max(Q[s]) - 1e-9]
            pi.append([1.0 / len(best) if a in best else 0.0 for a in range(A)])
    else:
        pi = []
        for s in range(S):
            m = max(Q[s])
            z = sum(math.exp(q - m) for q in Q[s])
            pi.append([math.exp(Q[s][a] - m) / z for a in range(A)])
    return V, Q, pi


def _state_reward_lists(mdp, r):
    return [[float(r[s])] * mdp.num_actions for s in range(mdp.num_states)]


def _assert_matches_reference(mdp, res, ref, atol=1e-9):
    V, Q, pi = (torch.tensor(x) for x in ref)
    live = ~mdp.terminal
    torch.testing.assert_close(res.V, V, rtol=0, atol=atol)
    torch.testing.assert_close(res.Q[live], Q[live], rtol=0, atol=atol)
    torch.testing.assert_close(res.policy[live], pi[live], rtol=0, atol=atol)


# ------------------------------------------------------------------------------- soft VI


@pytest.mark.parametrize("terminal", [(), (2,), (0, 5)])
@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_soft_vi_matches_loop_reference(terminal, grad):
    mdp = random_mdp(terminal=terminal, seed=len(terminal))
    r = torch.randn(6, generator=torch.Generator().manual_seed(7))
    res = soft_value_iteration(mdp, r, grad=grad)
    _assert_matches_reference(mdp, res, reference_soft_vi(mdp, _state_reward_lists(mdp, r)))
    assert (res.V[mdp.terminal] == 0).all()
    torch.testing.assert_close(res.log_policy.exp(), res.policy)
    torch.testing.assert_close(res.policy.sum(-1), torch.ones(6))
    assert res.iterations > 1


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("deterministic", [False, True])
@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_soft_and_hard_vi_on_mdps_where_every_trajectory_ends(sparse, deterministic, grad):
    mdp = dag_mdp(seed=3, sparse=sparse, deterministic=deterministic)
    r = torch.randn(7, generator=torch.Generator().manual_seed(4))
    ref_soft = reference_soft_vi(mdp, _state_reward_lists(mdp, r))
    _assert_matches_reference(mdp, soft_value_iteration(mdp, r, grad=grad), ref_soft, atol=1e-12)
    r_sa = torch.randn(7, 3, generator=torch.Generator().manual_seed(5))
    res = soft_value_iteration(mdp, r_sa, state_action=True, grad=grad)
    _assert_matches_reference(mdp, res, reference_soft_vi(mdp, r_sa.tolist()), atol=1e-12)
    ref_hard = reference_soft_vi(mdp, _state_reward_lists(mdp, r), hard=True)
    _assert_matches_reference(mdp, value_iteration(mdp, r), ref_hard, atol=1e-12)


def test_soft_vi_satisfies_soft_bellman_equations():
    mdp = random_mdp(terminal=(3,), seed=4)
    r = torch.randn(6, generator=torch.Generator().manual_seed(8))
    res = soft_value_iteration(mdp, r)
    T = mdp.dense_transitions()
    live = ~mdp.terminal
    Q = r[:, None] + mdp.gamma * torch.einsum("sat,t->sa", T, res.V)
    torch.testing.assert_close(res.Q[live], Q[live], rtol=0, atol=1e-10)
    torch.testing.assert_close(res.V[live], torch.logsumexp(Q, -1)[live], rtol=0, atol=1e-10)


def test_soft_vi_state_action_rewards_match_reference():
    mdp = random_mdp(terminal=(1,), seed=5)
    r_sa = torch.randn(6, 3, generator=torch.Generator().manual_seed(9))
    res = soft_value_iteration(mdp, r_sa, state_action=True)
    _assert_matches_reference(mdp, res, reference_soft_vi(mdp, r_sa.tolist()))


def test_state_action_reward_constant_in_a_equals_state_reward():
    mdp = random_mdp(seed=6)
    r = torch.randn(6, generator=torch.Generator().manual_seed(10))
    a = soft_value_iteration(mdp, r)
    b = soft_value_iteration(mdp, r[:, None].expand(6, 3).clone(), state_action=True)
    torch.testing.assert_close(a.V, b.V, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.policy, b.policy, rtol=0, atol=1e-12)


def test_sparse_mdp_gives_same_soft_vi():
    dense = random_mdp(terminal=(4,), seed=11)
    sparse = random_mdp(terminal=(4,), seed=11, sparse=True)
    r = torch.randn(6, generator=torch.Generator().manual_seed(12))
    a, b = soft_value_iteration(dense, r), soft_value_iteration(sparse, r)
    torch.testing.assert_close(a.V, b.V, rtol=0, atol=1e-11)
    torch.testing.assert_close(a.policy, b.policy, rtol=0, atol=1e-11)


@pytest.mark.parametrize("grad", ["implicit", "unroll"])
@pytest.mark.parametrize("state_action", [False, True])
def test_batched_rewards_equal_one_by_one(grad, state_action):
    mdp = random_mdp(terminal=(2,), seed=13)
    shape = (4, 6, 3) if state_action else (4, 6)
    R = torch.randn(*shape, generator=torch.Generator().manual_seed(14))
    batch = soft_value_iteration(mdp, R, state_action=state_action, grad=grad)
    assert batch.V.shape == (4, 6) and batch.policy.shape == (4, 6, 3)
    for b in range(4):
        one = soft_value_iteration(mdp, R[b], state_action=state_action, grad=grad)
        torch.testing.assert_close(batch.V[b], one.V, rtol=0, atol=1e-10)
        torch.testing.assert_close(batch.Q[b], one.Q, rtol=0, atol=1e-10)
        torch.testing.assert_close(batch.policy[b], one.policy, rtol=0, atol=1e-10)


def test_batched_rewards_with_two_batch_dims():
    mdp = random_mdp(seed=15)
    R = torch.randn(2, 3, 6, generator=torch.Generator().manual_seed(16))
    res = soft_value_iteration(mdp, R)
    assert res.V.shape == (2, 3, 6)
    one = soft_value_iteration(mdp, R[1, 2])
    torch.testing.assert_close(res.V[1, 2], one.V, rtol=0, atol=1e-10)


@pytest.mark.parametrize("scale", [1e4, -1e4])
@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_soft_vi_is_stable_for_huge_rewards(scale, grad):
    mdp = random_mdp(terminal=(5,), seed=17)
    r = (scale * torch.randn(6, generator=torch.Generator().manual_seed(18))).requires_grad_()
    res = soft_value_iteration(mdp, r, grad=grad)
    for x in (res.V, res.Q, res.policy, res.log_policy[res.policy > 0]):
        assert torch.isfinite(x).all()
    # At this scale soft VI is hard VI up to the log(A) entropy terms.
    hard = value_iteration(mdp, r.detach())
    live = ~mdp.terminal
    assert ((res.V - hard.V)[live] >= -1e-6).all()
    assert ((res.V - hard.V)[live] <= math.log(3) / (1 - mdp.gamma) + 1e-6).all()
    (g,) = torch.autograd.grad(res.V.sum(), r)
    assert torch.isfinite(g).all()


def test_soft_vi_large_rewards_match_reference():
    mdp = random_mdp(terminal=(0,), seed=19)
    r = 1e3 * torch.randn(6, generator=torch.Generator().manual_seed(20))
    res = soft_value_iteration(mdp, r)
    ref = reference_soft_vi(mdp, _state_reward_lists(mdp, r))
    torch.testing.assert_close(res.V, torch.tensor(ref[0]), rtol=1e-12, atol=1e-8)


@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_nonconvergence_raises_by_default(grad):
    mdp = random_mdp(seed=21)
    r = torch.randn(6, generator=torch.Generator().manual_seed(22))
    with pytest.raises(ConvergenceError, match="max_iter=5"):
        soft_value_iteration(mdp, r, max_iter=5, grad=grad)


@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_nonconvergence_warns_on_request(grad):
    mdp = random_mdp(seed=21)
    r = torch.randn(6, generator=torch.Generator().manual_seed(22))
    with pytest.warns(RuntimeWarning, match="did not converge"):
        res = soft_value_iteration(mdp, r, max_iter=5, grad=grad, on_nonconvergence="warn", method="vi")
    assert res.iterations == 5
    # Exactly five backups from V = 0.
    ref = reference_soft_vi(mdp, _state_reward_lists(mdp, r), iters=5)
    torch.testing.assert_close(res.V, torch.tensor(ref[0]), rtol=0, atol=1e-12)


def test_converges_within_budget_without_warning(recwarn):
    mdp = random_mdp(seed=21)
    r = torch.randn(6, generator=torch.Generator().manual_seed(22))
    soft_value_iteration(mdp, r, on_nonconvergence="warn")
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_tolerance_controls_accuracy():
    mdp = random_mdp(seed=23)
    r = torch.randn(6, generator=torch.Generator().manual_seed(24))
    loose = soft_value_iteration(mdp, r, tol=1e-3, method="vi")
    tight = soft_value_iteration(mdp, r, method="vi")
    assert loose.iterations < tight.iterations
    err = (loose.V - tight.V).abs().max().item()
    assert 0 < err < 1e-3 * tight.V.abs().max().item() / (1 - mdp.gamma)


def test_invalid_arguments():
    mdp = random_mdp()
    with pytest.raises(ValueError, match="grad"):
        soft_value_iteration(mdp, torch.zeros(6), grad="magic")
    with pytest.raises(ValueError, match="reward: expected shape"):
        soft_value_iteration(mdp, torch.zeros(5))
    with pytest.raises(ValueError, match="reward: with state_action=True"):
        soft_value_iteration(mdp, torch.zeros(6), state_action=True)
    with pytest.raises(ValueError, match="reward: contains NaN"):
        soft_value_iteration(mdp, torch.tensor([0.0, float("nan"), 0, 0, 0, 0]))
    with pytest.raises(TypeError, match="dtype"):
        soft_value_iteration(mdp.to(dtype=torch.float32), torch.zeros(6))
    with pytest.raises(ValueError, match="max_iter"):
        soft_value_iteration(mdp, torch.zeros(6), max_iter=0)
    with pytest.raises(ValueError, match="on_nonconvergence"):
        soft_value_iteration(mdp, torch.zeros(6), max_iter=2, on_nonconvergence="shrug")


def test_float32_mdp_runs_in_float32():
    mdp = random_mdp(terminal=(1,), seed=25).to(dtype=torch.float32)
    r = torch.randn(6, generator=torch.Generator().manual_seed(26)).float()
    res = soft_value_iteration(mdp, r)
    assert res.V.dtype == torch.float32
    ref = reference_soft_vi(mdp.to(dtype=torch.float64), _state_reward_lists(mdp, r.double()))
    torch.testing.assert_close(res.V, torch.tensor(ref[0], dtype=torch.float32), rtol=0, atol=1e-4)


# ------------------------------------------------------------------------------ hard VI


@pytest.mark.parametrize("terminal", [(), (3,)])
def test_value_iteration_matches_loop_reference(terminal):
    mdp = random_mdp(terminal=terminal, seed=27)
    r = torch.randn(6, generator=torch.Generator().manual_seed(28))
    res = value_iteration(mdp, r)
    _assert_matches_reference(mdp, res, reference_soft_vi(mdp, _state_reward_lists(mdp, r), hard=True))
    # The policy is greedy: deterministic here (no ties in a random MDP).
    live = ~mdp.terminal
    assert ((res.policy[live] == 0) | (res.policy[live] == 1)).all()
    torch.testing.assert_close(res.log_policy, res.policy.log())


def test_value_iteration_state_action_matches_reference():
    mdp = random_mdp(terminal=(0,), seed=29)
    r_sa = torch.randn(6, 3, generator=torch.Generator().manual_seed(30))
    res = value_iteration(mdp, r_sa, state_action=True)
    _assert_matches_reference(mdp, res, reference_soft_vi(mdp, r_sa.tolist(), hard=True))


def test_value_iteration_splits_ties_uniformly():
    # Actions 0 and 2 lead to the same next-state distribution, action 1 elsewhere.
    # State 0 -> (a0, a2) state 1 (+1 reward), a1 state 2 (0 reward); 1 and 2 end in terminal 3.
    T = torch.zeros(4, 3, 4)
    T[0, 0, 1] = T[0, 2, 1] = T[0, 1, 2] = 1.0
    T[1:, :, 3] = 1.0
    phi = torch.tensor([[0.0], [1.0], [0.0], [0.0]])
    mdp = TabularMDP(T, phi, 0.5, [1.0, 0, 0, 0], [False, False, False, True])
    res = value_iteration(mdp, phi[:, 0])
    torch.testing.assert_close(res.policy[0], torch.tensor([0.5, 0.0, 0.5]))
    torch.testing.assert_close(res.policy[1], torch.ones(3) / 3)  # all actions equal there
    torch.testing.assert_close(res.V, torch.tensor([0.5, 1.0, 0.0, 0.0]))
    assert res.log_policy[0, 1] == -math.inf


def test_value_iteration_batched_and_nonconvergence():
    mdp = random_mdp(seed=31)
    R = torch.randn(3, 6, generator=torch.Generator().manual_seed(32))
    batch = value_iteration(mdp, R)
    for b in range(3):
        torch.testing.assert_close(batch.V[b], value_iteration(mdp, R[b]).V, rtol=0, atol=1e-10)
    with pytest.raises(ConvergenceError):
        value_iteration(mdp, R, max_iter=3)
    with pytest.warns(RuntimeWarning):
        value_iteration(mdp, R, max_iter=3, on_nonconvergence="warn")


def test_soft_vi_upper_bounds_hard_vi():
    # logsumexp >= max, so the soft value dominates the optimal one everywhere.
    mdp = random_mdp(terminal=(2,), seed=33)
    r = torch.randn(6, generator=torch.Generator().manual_seed(34))
    soft, hard = soft_value_iteration(mdp, r), value_iteration(mdp, r)
    live = ~mdp.terminal
    assert (soft.V[live] > hard.V[live]).all()
    # Scaling the reward up sharpens the soft policy onto the hard one.
    sharp = soft_value_iteration(mdp, 200 * r)
    torch.testing.assert_close(sharp.policy[live], hard.policy[live], rtol=0, atol=1e-6)


# ------------------------------------------------------- cycles: soft policy iteration (Newton)


@pytest.mark.parametrize("linear", ["dense", "gmres", "splu"])
@pytest.mark.parametrize("state_action", [False, True])
def test_newton_matches_value_iteration_at_gamma_099(linear, state_action):
    mdp = random_mdp(S=8, A=3, gamma=0.99, terminal=(5,), seed=40, sparse=linear != "dense")
    g = torch.Generator().manual_seed(41)
    r = torch.randn(3, 8, 3, generator=g) if state_action else torch.randn(3, 8, generator=g)
    ref = soft_value_iteration(mdp, r, state_action=state_action, method="vi", tol=1e-15, max_iter=10**5)
    res = soft_value_iteration(mdp, r, state_action=state_action, linear_method=linear)
    assert 10 * res.iterations < ref.iterations  # backups, the sweeps between Newton steps included
    assert float((res.V - ref.V).abs().max() / ref.V.abs().max()) < 1e-10
    torch.testing.assert_close(res.policy, ref.policy, rtol=0, atol=1e-10)
    for b in range(3):  # batched == one at a time
        one = soft_value_iteration(mdp, r[b], state_action=state_action, linear_method=linear)
        torch.testing.assert_close(one.V, res.V[b], rtol=0, atol=1e-11)


def test_newton_nonconvergence_names_the_residual():
    mdp = random_mdp(S=6, gamma=0.99, seed=42)
    r = torch.randn(6, generator=torch.Generator().manual_seed(43))
    with pytest.raises(ConvergenceError, match=r"relative residual [0-9.e+-]+ > tol=1e-12 after 0 Newton"):
        soft_value_iteration(mdp, r, max_iter=11)  # the budget ends after the warm-up sweeps
    with pytest.raises(ValueError, match="method: expected 'auto', 'newton', 'pi' or 'vi'"):
        soft_value_iteration(mdp, r, method="policy-iteration")
    with pytest.raises(ValueError, match="method: expected one of"):
        soft_value_iteration(mdp, r, linear_method="lu")


@pytest.mark.parametrize("method", ["newton", "vi"])
@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_init_from_a_nearby_solution_reaches_the_same_fixed_point_in_fewer_backups(method, grad):
    from torch_aitl.envs.gridworld import make_gridworld

    mdp = make_gridworld(6, gamma=0.99, seed=3).mdp
    g = torch.Generator().manual_seed(44)
    lam = torch.randn(2, mdp.num_features, generator=g, dtype=mdp.dtype)
    nearby = soft_value_iteration(mdp, lam @ mdp.features_masked.T, method=method)
    lam2 = (lam + 1e-3 * torch.randn(lam.shape, generator=g, dtype=mdp.dtype)).requires_grad_()
    cold = soft_value_iteration(mdp, lam2 @ mdp.features_masked.T, method=method, grad=grad)
    warm = soft_value_iteration(mdp, lam2 @ mdp.features_masked.T, method=method, grad=grad, init=nearby.V)
    if grad == "unroll" and method == "vi":  # the unrolled derivative still starts from 0 and must converge
        assert warm.iterations <= cold.iterations
    else:
        assert warm.iterations < cold.iterations
    torch.testing.assert_close(warm.V, cold.V, rtol=0, atol=1e-9 * float(cold.V.abs().max()))
    # The start is a constant: the gradient is the fixed point's, as without it.
    (g_cold,) = torch.autograd.grad(cold.V.sum(), lam2)
    (g_warm,) = torch.autograd.grad(warm.V.sum(), lam2)
    torch.testing.assert_close(g_warm, g_cold, rtol=1e-7, atol=1e-7)


def test_init_bad_values_are_named():
    mdp = random_mdp(S=6, gamma=0.99, seed=45)
    r = torch.randn(6, generator=torch.Generator().manual_seed(46))
    with pytest.raises(ValueError, match=r"init: expected shape \(6,\)"):
        soft_value_iteration(mdp, r, init=torch.zeros(5))
    with pytest.raises(ValueError, match="init: expected finite values"):
        soft_value_iteration(mdp, r, init=torch.full((6,), float("nan")))
    with pytest.raises(TypeError, match="init: expected a tensor"):
        soft_value_iteration(mdp, r, init=[0.0] * 6)


# ------------------------------------- cycles: value-iteration sweeps between the Newton steps


def _newton_steps(monkeypatch):
    """The tolerances of the Newton steps' linear solves, recorded as soft VI runs."""
    import torch_aitl.planning as planning

    calls = []
    solve = planning.solve_forward

    def counted(*args, **kw):
        calls.append(kw["tol"])
        return solve(*args, **kw)

    monkeypatch.setattr(planning, "solve_forward", counted)
    return calls


def _bellman_residual(mdp, r, V):
    from torch_aitl.planning import _state_action_reward, soft_bellman_backup

    _, BV = soft_bellman_backup(mdp, _state_action_reward(mdp, r, False), V)
    return float((BV - V).abs().max() / V.abs().max().clamp_min(1.0))


@pytest.mark.parametrize("gamma", [0.99, 0.999])
@pytest.mark.parametrize("linear", ["dense", "splu", "gmres"])
def test_sweeps_between_newton_steps_save_newton_steps_and_keep_the_fixed_point(gamma, linear, monkeypatch):
    import torch_aitl.planning as planning
    from torch_aitl.envs.gridworld import make_gridworld

    mdp = make_gridworld(16, gamma=gamma, walls=[(4, 4)], goals=[(15, 15)], seed=5).mdp
    assert mdp.num_states >= planning.SWEEP_MIN_STATES and mdp.depth is None
    r = torch.randn(2, mdp.num_features, generator=torch.Generator().manual_seed(47)) @ mdp.features_masked.T
    steps = _newton_steps(monkeypatch)
    res = soft_value_iteration(mdp, r, linear_method=linear)
    with_sweeps = len(steps)
    assert res.newton_steps == with_sweeps
    steps.clear()
    ref = soft_value_iteration(mdp, r, linear_method="dense", method="pi")  # plain soft policy iteration
    assert with_sweeps < len(steps) == ref.newton_steps
    assert res.iterations > ref.iterations  # the sweeps are backups
    for V in (res.V, ref.V):
        assert max(_bellman_residual(mdp, r[b], V[b]) for b in range(2)) <= 1e-12
    assert float((res.V - ref.V).abs().max() / ref.V.abs().max()) < 1e-10
    torch.testing.assert_close(res.policy, ref.policy, rtol=0, atol=1e-10)
    one = soft_value_iteration(mdp, r[1], linear_method=linear)  # batched == one at a time
    torch.testing.assert_close(one.V, res.V[1], rtol=0, atol=1e-10 * float(res.V.abs().max()))


def test_budget_running_out_in_the_sweeps_names_the_residual():
    from torch_aitl.envs.gridworld import make_gridworld

    mdp = make_gridworld(16, gamma=0.99, seed=6).mdp
    r = torch.randn(mdp.num_features, generator=torch.Generator().manual_seed(48)) @ mdp.features_masked.T
    full = soft_value_iteration(mdp, r)
    budget = 10 + 1 + 15  # warm-up, first Newton test, then the sweeps after the first step
    assert full.iterations > budget
    with pytest.raises(ConvergenceError, match=r"relative residual [0-9.e+-]+ > tol=1e-12 after 1 Newton .* "
                                               r"26 Bellman backups \(max_iter=26\)"):
        soft_value_iteration(mdp, r, max_iter=budget)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        res = soft_value_iteration(mdp, r, max_iter=budget, on_nonconvergence="warn")
    assert res.iterations == budget
    assert _bellman_residual(mdp, r, res.V) > 1e-12


@pytest.mark.parametrize("state_action", [False, True])
def test_unrolled_gradient_through_the_sweeps_is_the_implicit_one(state_action):
    from torch_aitl.envs.gridworld import make_gridworld

    mdp = make_gridworld(15, gamma=0.99, goals=[(0, 14)], seed=7).mdp
    g = torch.Generator().manual_seed(49)
    lam = torch.randn(mdp.num_features, generator=g, requires_grad=True)
    w = torch.randn(mdp.num_states, generator=g)
    grads = []
    for grad in ("implicit", "unroll"):
        r = lam @ mdp.features_masked.T
        if state_action:
            r = r.unsqueeze(-1) * torch.linspace(0.5, 1.5, mdp.num_actions)
        res = soft_value_iteration(mdp, r, state_action=state_action, grad=grad, linear_method="splu",
                                   adjoint_method="splu")
        grads.append(torch.autograd.grad((res.V * w).sum() + res.log_policy[..., 1].sum(), lam)[0])
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-9, atol=1e-9 * float(grads[0].abs().max()))


@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_gradcheck_with_sweeps_between_newton_steps(grad, monkeypatch):
    import torch_aitl.planning as planning

    monkeypatch.setattr(planning, "SWEEP_MIN_STATES", 0)  # sweeps on a small MDP too
    mdp = random_mdp(S=7, A=3, gamma=0.99, terminal=(2,), seed=50, sparse=True)
    r = torch.randn(2, 7, generator=torch.Generator().manual_seed(51), requires_grad=True)
    steps = _newton_steps(monkeypatch)
    soft_value_iteration(mdp, r.detach(), linear_method="splu")
    monkeypatch.setattr(planning, "SWEEP_MIN_STATES", 10**9)
    n_with = len(steps)
    steps.clear()
    soft_value_iteration(mdp, r.detach(), linear_method="splu")
    assert n_with < len(steps)  # the sweeps ran
    monkeypatch.setattr(planning, "SWEEP_MIN_STATES", 0)

    def f(r):
        res = soft_value_iteration(mdp, r, grad=grad, tol=1e-14, linear_method="splu", adjoint_method="splu")
        return res.V, res.policy

    assert torch.autograd.gradcheck(f, (r,), eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("state_action", [False, True])
@pytest.mark.parametrize("product", ["scipy", "torch"])
def test_fast_state_major_backups_equal_the_soft_bellman_backup(dtype, state_action, product):
    from torch_aitl.planning import _Backups, _state_action_reward, soft_bellman_backup

    mdp = random_mdp(S=9, A=3, gamma=0.95, terminal=(4,), seed=52, sparse=True).to(dtype)
    g = torch.Generator().manual_seed(53)
    r = torch.randn(2, 3, 9, 3, generator=g) if state_action else torch.randn(2, 3, 9, generator=g)
    r_sa = _state_action_reward(mdp, r.to(dtype), state_action)
    V = torch.randn(2, 3, 9, generator=g).to(dtype)
    backup = _Backups(mdp, r_sa)
    assert backup.fast
    if product == "torch":
        backup.scipy = None  # the path a GPU takes
    policy, BV = backup(backup.to_state_major(V))
    Q, want = soft_bellman_backup(mdp, r_sa, V)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(backup.from_state_major(BV), want, rtol=tol, atol=tol)
    torch.testing.assert_close(policy().reshape(2, 3, 9, 3), torch.softmax(Q, -1), rtol=tol, atol=tol)
    assert BV.dtype == dtype
