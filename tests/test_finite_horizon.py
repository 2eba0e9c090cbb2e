"""Discount 1 and the finite horizon: soft VI, evaluation, sampling, likelihood, against slow references."""

import itertools
import math

import pytest
import torch

from torch_aitl.demonstrations import discounted_feature_counts, sample_trajectories
from torch_aitl.evaluation import feature_expectations, finite_horizon_occupancy, occupancy_from, policy_value
from torch_aitl.likelihood import causal_log_likelihood, expected_causal_log_likelihood
from torch_aitl.mdp import TabularMDP
from torch_aitl.planning import soft_value_iteration

D = torch.float64


def random_mdp(S=5, A=3, gamma=0.9, seed=0, terminal=None, sparse=False):
    g = torch.Generator().manual_seed(seed)
    T = torch.rand(S, A, S, generator=g, dtype=D) ** 3
    T /= T.sum(-1, keepdim=True)
    phi = torch.rand(S, 2, generator=g, dtype=D)
    p0 = torch.rand(S, generator=g, dtype=D)
    p0 /= p0.sum()
    if sparse:
        return TabularMDP(None, phi, gamma, p0, terminal, next_states=torch.arange(S).expand(S, A, S).clone(),
                          next_probs=T)
    return TabularMDP(T, phi, gamma, p0, terminal)


def loop_soft_vi(mdp, r, H):
    """``V[t][s]``, ``Q[t][s][a]`` by the definition, one scalar at a time."""
    T = mdp.dense_transitions()
    S, A = mdp.num_states, mdp.num_actions
    V = [[0.0] * S for _ in range(H + 1)]
    Q = [[[0.0] * A for _ in range(S)] for _ in range(H)]
    for t in reversed(range(H)):
        for s in range(S):
            if mdp.terminal[s]:
                continue
            for a in range(A):
                Q[t][s][a] = float(r[s]) + mdp.gamma * sum(float(T[s, a, j]) * V[t + 1][j] for j in range(S))
            V[t][s] = math.log(sum(math.exp(q) for q in Q[t][s]))
    return V[:H], Q


@pytest.mark.parametrize("gamma", [0.5, 1.0])
@pytest.mark.parametrize("sparse", [False, True])
def test_finite_horizon_soft_vi_matches_the_definition(gamma, sparse):
    terminal = torch.tensor([False, False, False, True, False])
    mdp = random_mdp(gamma=gamma, terminal=terminal, sparse=sparse)
    r = torch.tensor([0.3, -1.0, 0.5, 2.0, 0.1], dtype=D)
    sv = soft_value_iteration(mdp, r, horizon=4)
    V, Q = loop_soft_vi(mdp, r, 4)
    assert sv.horizon == 4 and sv.V.shape == (4, 5) and sv.policy.shape == (4, 5, 3)
    assert torch.allclose(sv.V, torch.tensor(V, dtype=D), atol=1e-12)
    assert torch.allclose(sv.Q[:, ~terminal], torch.tensor(Q, dtype=D)[:, ~terminal], atol=1e-12)


def brute_force_mu(mdp, policy, start, H):
    """``sum_{t<H} gamma^t E[phi(s_t)]`` by enumerating every state-action path of ``H`` steps (no terminals)."""
    T = mdp.dense_transitions()
    S, A = mdp.num_states, mdp.num_actions
    mu = torch.zeros(mdp.num_features, dtype=D)
    for rest in itertools.product(range(S), repeat=H - 1):
        for acts in itertools.product(range(A), repeat=H - 1):
            path, p = (start,) + rest, 1.0
            for t in range(H - 1):
                p *= float(policy[t, path[t], acts[t]]) * float(T[path[t], acts[t], path[t + 1]])
            mu += p * sum(mdp.gamma ** t * mdp.features[path[t]] for t in range(H))
    return mu


@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_finite_horizon_feature_expectations_occupancy_and_value_brute_force(gamma):
    mdp = random_mdp(S=3, A=2, gamma=gamma)
    r = torch.tensor([0.5, -0.2, 1.0], dtype=D)
    H = 3
    pi = soft_value_iteration(mdp, r, horizon=H).policy
    mu = feature_expectations(mdp, pi, horizon=H)
    for s in range(3):
        assert torch.allclose(mu[s], brute_force_mu(mdp, pi, s, H), atol=1e-12)
    rho = occupancy_from(mdp, pi, mdp.initial, horizon=H)
    assert torch.allclose(rho @ mdp.features, mdp.initial @ mu, atol=1e-12)
    assert abs(float(rho.sum()) - sum(gamma ** t for t in range(H))) < 1e-12  # no terminal state: all mass stays
    V = policy_value(mdp, pi, r, horizon=H)
    rho_s = torch.stack([occupancy_from(mdp, pi, torch.eye(3, dtype=D)[s], horizon=H) for s in range(3)])
    assert torch.allclose(V, rho_s @ r, atol=1e-12)
    V_sa = policy_value(mdp, pi, r[:, None].expand(3, 2), state_action=True, horizon=H)
    assert torch.allclose(V_sa, V, atol=1e-12)


def test_time_indexed_shape_errors_name_both_shapes():
    mdp = random_mdp()
    sv = soft_value_iteration(mdp, torch.zeros(5, dtype=D), horizon=4)
    stationary = sv.policy[0]
    with pytest.raises(ValueError, match=r"policy: with horizon=4 .*\(\.\.\., 4, 5, 3\).*got \(5, 3\)"):
        feature_expectations(mdp, stationary, horizon=4)
    with pytest.raises(ValueError, match=r"policy: with horizon=3 .*got \(4, 5, 3\)"):
        occupancy_from(mdp, sv.policy, mdp.initial, horizon=3)
    with pytest.raises(ValueError, match=r"log_policy: with horizon=4 .*got \(5, 3\)"):
        causal_log_likelihood(stationary.log(), sample_trajectories(mdp, stationary, [0], horizon=4), 1.0, horizon=4)
    with pytest.raises(ValueError, match=r"policy: with time_indexed=True expected .*\(4, 5, 3\), got \(5, 3\)"):
        sample_trajectories(mdp, stationary, [0, 1], horizon=4, time_indexed=True)
    with pytest.raises(ValueError, match=r"policy: expected a stationary .*got \(2, 4, 5, 3\).*time_indexed=True"):
        sample_trajectories(mdp, sv.policy.expand(2, 4, 5, 3), [0, 1], horizon=4)
    demos = sample_trajectories(mdp, stationary, [0], horizon=6)
    with pytest.raises(ValueError, match="demos: trajectories of up to 6 steps"):
        causal_log_likelihood(sv.log_policy, demos, 1.0, horizon=4)


def test_time_indexed_sampling_follows_each_steps_policy():
    mdp = random_mdp(S=4, A=2, gamma=1.0)
    # step 0 always action 0, step 1 always action 1, step 2 uniform
    pi = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]], dtype=D)[:, None, :].expand(3, 4, 2).contiguous()
    demos = sample_trajectories(mdp, pi, torch.zeros(4000, dtype=torch.long), horizon=3, time_indexed=True,
                                generator=torch.Generator().manual_seed(0))
    assert bool((demos.actions[:, 0] == 0).all()) and bool((demos.actions[:, 1] == 1).all())
    assert abs(float(demos.actions[:, 2].double().mean()) - 0.5) < 0.03
    # state marginals match the exact time-indexed distributions
    dist = finite_horizon_occupancy(mdp, pi, torch.eye(4, dtype=D)[0])
    for t in range(4):
        emp = torch.bincount(demos.states[:, t], minlength=4).double() / 4000
        assert (emp - dist[t]).abs().max() < 0.03
    # one policy per trajectory: each trajectory follows its own row
    both = torch.stack([pi, pi.flip(-1)])
    d2 = sample_trajectories(mdp, both, torch.tensor([0, 0]), horizon=3, time_indexed=True,
                             generator=torch.Generator().manual_seed(1))
    assert d2.actions[:, :2].tolist() == [[0, 1], [1, 0]]


@pytest.mark.parametrize("gamma", [0.9, 1.0])
@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_finite_horizon_gradient_of_causal_log_likelihood_is_the_feature_gap(gamma, grad):
    """Deterministic transitions: ``d L(xi) / d lambda = mu^xi - mu^{pi_lambda, s_0}`` with the H-step ``mu``."""
    S, A, H = 6, 3, 5
    g = torch.Generator().manual_seed(3)
    succ = torch.randint(0, S, (S, A), generator=g)
    T = torch.nn.functional.one_hot(succ, S).to(D)
    phi = torch.rand(S, 3, generator=g, dtype=D)
    mdp = TabularMDP(T, phi, gamma, torch.full((S,), 1 / S, dtype=D))
    lam0 = torch.randn(3, generator=g, dtype=D)
    pi = soft_value_iteration(mdp, phi @ lam0, horizon=H).policy
    demos = sample_trajectories(mdp, pi, torch.arange(S), horizon=H, time_indexed=True, generator=g)
    lam = lam0.clone().requires_grad_()
    sv = soft_value_iteration(mdp, mdp.features_masked @ lam, horizon=H, grad=grad)
    L = causal_log_likelihood(sv.log_policy, demos, gamma, horizon=H).sum()
    (auto,) = torch.autograd.grad(L, lam)
    mu = feature_expectations(mdp, sv.policy.detach(), horizon=H)
    closed = (discounted_feature_counts(mdp, demos) - mu[demos.start_states]).sum(0)
    assert torch.allclose(auto, closed, atol=1e-10)
    # and the telescoped value: sum gamma^t r(s_t) - V_0(s_0)
    telescoped = (discounted_feature_counts(mdp, demos) @ lam - sv.V[0, demos.start_states]).sum()
    assert abs(float((L - telescoped).detach())) < 1e-10


@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_gradcheck_finite_horizon_soft_vi_both_modes(grad):
    mdp = random_mdp(S=4, A=2, gamma=1.0, terminal=torch.tensor([False, False, True, False]))
    r = torch.randn(4, 2, dtype=D, requires_grad=True)
    w = torch.randn(3, 4, 2, dtype=D)

    def f(r):
        sv = soft_value_iteration(mdp, r, state_action=True, horizon=3, grad=grad)
        return (sv.V * w[..., 0]).sum() + (sv.log_policy * w).sum()

    assert torch.autograd.gradcheck(f, (r,))


def test_expected_causal_log_likelihood_finite_horizon_against_samples_and_gradient():
    mdp = random_mdp(S=4, A=2, gamma=1.0)
    H = 4
    expert = soft_value_iteration(mdp, torch.tensor([1.0, 0.0, -1.0, 0.5], dtype=D), horizon=H)
    lam = torch.zeros(2, dtype=D, requires_grad=True)
    sv = soft_value_iteration(mdp, mdp.features @ lam, horizon=H)
    E = expected_causal_log_likelihood(mdp, sv.log_policy, expert.policy, mdp.initial, horizon=H)
    demos = sample_trajectories(mdp, expert.policy, torch.multinomial(mdp.initial, 20000, True,
                                generator=torch.Generator().manual_seed(0)), horizon=H, time_indexed=True,
                                generator=torch.Generator().manual_seed(1))
    emp = causal_log_likelihood(sv.log_policy, demos, 1.0, horizon=H).mean()
    assert abs(float((E - emp).detach())) < 0.03
    # in expectation the gradient is still the H-step feature gap, exactly
    (g,) = torch.autograd.grad(E, lam)
    mu_E = mdp.initial @ feature_expectations(mdp, expert.policy, horizon=H)
    mu_pi = mdp.initial @ feature_expectations(mdp, sv.policy.detach(), horizon=H)
    assert torch.allclose(g, mu_E - mu_pi, atol=1e-12)


# ------------------------------------------------------------------------ gamma = 1, infinite horizon


def proper_chain():
    """States 0..3 then terminal 4: action 0 moves right, action 1 stays w.p. 0.5 (else moves right)."""
    S = 5
    T = torch.zeros(S, 2, S, dtype=D)
    for s in range(4):
        T[s, 0, s + 1] = 1.0
        T[s, 1, s] = 0.5
        T[s, 1, s + 1] = 0.5
    T[4, :, 4] = 1.0
    return TabularMDP(T, torch.eye(S, dtype=D), 1.0, torch.eye(S, dtype=D)[0], torch.arange(S) == 4)


def test_gamma_one_proper_mdp_soft_vi_policy_evaluation_and_occupancy():
    mdp = proper_chain()
    assert mdp.depth is None and not bool(mdp.improper_states().any())
    r = torch.tensor([-1.0, 0.5, -0.2, 0.3, 0.0], dtype=D)
    sv = soft_value_iteration(mdp, r)
    # the fixed point of the undiscounted soft Bellman equation
    Q = r[:, None] * mdp.nonterminal[:, None] + mdp.expect_next(sv.V)
    assert torch.allclose(sv.V, torch.logsumexp(Q, -1) * mdp.nonterminal, atol=1e-10)
    # a long finite horizon converges to it
    assert torch.allclose(soft_value_iteration(mdp, r, horizon=400).V[0], sv.V, atol=1e-9)
    vi = soft_value_iteration(mdp, r, method="vi")
    assert torch.allclose(vi.V, sv.V, atol=1e-9)
    # expected visits: from state 0 under the soft policy, rho sums to the expected episode length
    rho = occupancy_from(mdp, sv.policy, mdp.initial)
    stay = sv.policy[:4, 1] * 0.5
    assert torch.allclose(rho[:4], 1 / (1 - stay), atol=1e-10)
    mu = feature_expectations(mdp, sv.policy)
    assert torch.allclose(mu[0], rho, atol=1e-10)


@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_gamma_one_gradient_identity_infinite_horizon(grad):
    mdp = proper_chain()
    lam = torch.tensor([0.2, -0.1, 0.4, 0.0, 0.0], dtype=D, requires_grad=True)
    V = soft_value_iteration(mdp, mdp.features_masked @ lam, grad=grad).V
    (g,) = torch.autograd.grad(V[0], lam)
    pi = soft_value_iteration(mdp, mdp.features_masked @ lam.detach()).policy
    assert torch.allclose(g, feature_expectations(mdp, pi)[0], atol=1e-8)
    assert torch.autograd.gradcheck(lambda x: soft_value_iteration(mdp, x, grad=grad).V, (lam,))


def test_gamma_one_improper_mdp_is_refused_naming_state_and_cycle():
    T = torch.zeros(3, 2, 3, dtype=D)
    T[0, 0, 1] = 1.0  # 0 -> 1
    T[0, 1, 2] = 1.0  # 0 -> terminal 2
    T[1, 0, 0] = 1.0  # 1 -> 0: the cycle 0 -> 1 -> 0
    T[1, 1, 2] = 1.0
    T[2, :, 2] = 1.0
    mdp = TabularMDP(T, torch.eye(3, dtype=D), 1.0, torch.eye(3, dtype=D)[0], torch.tensor([False, False, True]))
    assert mdp.improper_states().tolist() == [True, True, False]
    with pytest.raises(ValueError, match=r"not proper.*from state 0, action 0.*cycle 0 -> 1 -> 0"):
        soft_value_iteration(mdp, torch.zeros(3, dtype=D))
    with pytest.raises(ValueError, match="policy evaluation at gamma = 1: the MDP is not proper"):
        feature_expectations(mdp, torch.full((3, 2), 0.5, dtype=D))
    with pytest.raises(ValueError, match="occupancies at gamma = 1"):
        occupancy_from(mdp, torch.full((3, 2), 0.5, dtype=D), mdp.initial)
    # a finite horizon is fine at gamma = 1 on the same MDP
    sv = soft_value_iteration(mdp, torch.zeros(3, dtype=D), horizon=3)
    assert torch.isfinite(sv.V).all()
    # and gamma < 1 is fine on the infinite horizon
    assert torch.isfinite(soft_value_iteration(TabularMDP(T, torch.eye(3, dtype=D), 0.9, mdp.initial, mdp.terminal),
                                               torch.zeros(3, dtype=D)).V).all()


def test_gamma_above_one_refused():
    with pytest.raises(ValueError, match=r"gamma: expected a discount in \[0, 1\], got 1.01"):
        random_mdp(gamma=1.01)


def test_float32_table_checked_at_its_own_precision_and_renormalised_explicitly():
    g = torch.Generator().manual_seed(0)
    T32 = torch.rand(20, 3, 20, generator=g, dtype=torch.float32)
    T32 /= T32.sum(-1, keepdim=True)
    off = float((T32.double().sum(-1) - 1).abs().max())
    assert 1e-8 < off < 1e-6  # what seals' float32 random MDPs have
    phi = torch.eye(20, dtype=D)
    p0 = torch.full((20,), 1 / 20, dtype=D)
    mdp = TabularMDP(T32, phi, 1.0, p0)  # stored in float64, checked in float32
    assert mdp.dtype == D and float((mdp.transitions.sum(-1) - 1).abs().max()) == pytest.approx(off)
    fixed = TabularMDP(T32, phi, 1.0, p0, renormalize=True)
    assert float((fixed.transitions.sum(-1) - 1).abs().max()) < 1e-15
    T32_np = T32.numpy()
    assert TabularMDP(T32_np, phi, 1.0, p0).dtype == D  # numpy float32 too
    with pytest.raises(ValueError, match=r"transitions\[0, 0\] sums to .*within 1e-08, the tolerance of torch.float64"):
        TabularMDP(T32.double() * 1.000001, phi, 1.0, p0)


# ------------------------------------------------------------------------------- batch MCE-IRL


@pytest.mark.parametrize("method", ["gradient", "newton", "lbfgs", "damped"])
@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_batch_mce_irl_finite_horizon_recovers_the_feature_expectations(method, gamma):
    from torch_aitl.learners import batch_mce_irl

    mdp = random_mdp(S=6, A=3, gamma=gamma, seed=2)
    H = 5
    lam_star = torch.tensor([1.0, -0.5], dtype=D)
    pi = soft_value_iteration(mdp, mdp.features @ lam_star, horizon=H).policy
    mu_star = feature_expectations(mdp, pi, horizon=H)
    starts = torch.tensor([0, 2, 4])
    kw = {"lr": 2.0, "iters": 3000, "tol": 1e-11} if method == "gradient" else {}
    lam = batch_mce_irl(mdp, mu_star[starts], starts, method=method, horizon=H, **kw)
    mu = feature_expectations(mdp, soft_value_iteration(mdp, mdp.features @ lam, horizon=H).policy, horizon=H)
    assert (mu[starts].mean(0) - mu_star[starts].mean(0)).abs().max() < 1e-8
    # and it is not the infinite-horizon answer: that model's counts differ
    if method == "newton":
        lam_inf = batch_mce_irl(mdp, mu_star[starts], starts, method="newton") if gamma < 1 else None
        assert lam_inf is None or (lam_inf - lam).abs().max() > 1e-3


def test_batch_mce_irl_newton_finite_horizon_batched_over_runs_equals_one_at_a_time():
    from torch_aitl.learners import batch_mce_irl

    mdp = random_mdp(S=6, A=3, gamma=1.0, seed=4)
    H = 4
    starts = torch.tensor([1, 3])
    mus = torch.stack([feature_expectations(mdp, soft_value_iteration(mdp, mdp.features @ torch.tensor(l, dtype=D),
                                                                        horizon=H).policy, horizon=H)[starts]
                       for l in ([0.5, 0.2], [-1.0, 1.0])])
    both = batch_mce_irl(mdp, mus, starts, method="newton", horizon=H)
    one = torch.stack([batch_mce_irl(mdp, m, starts, method="newton", horizon=H) for m in mus])
    assert torch.allclose(both, one, atol=1e-10)


def test_batch_fit_toward_an_unreachable_target_stops_with_a_message_about_the_fit():
    from torch_aitl.learners import FitDiverged, batch_mce_irl

    mdp = random_mdp(S=5, A=2, gamma=0.9)
    # feature counts far outside what any policy reaches: the optimum is at infinity
    with pytest.raises(FitDiverged, match=r"batch_mce_irl: diverged at iteration \d+: the parameters' norm is"):
        batch_mce_irl(mdp, torch.full((1, 2), 50.0, dtype=D), torch.tensor([0]), lr=1e5, iters=100)


def test_fit_reward_warns_when_it_stops_unconverged():
    from torch_aitl.fit import fit_reward

    mdp = random_mdp(S=6, A=3, gamma=0.9, seed=5)
    mdp = TabularMDP(mdp.transitions, torch.eye(6, dtype=D), 0.9, mdp.initial)  # one-hot on a stochastic MDP
    pi = torch.full((6, 3), 1 / 3, dtype=D)
    demos = sample_trajectories(mdp, pi, torch.arange(6).repeat(3), horizon=30, generator=torch.Generator().manual_seed(0))
    with pytest.warns(RuntimeWarning, match=r"did not converge: the budget max_iter=3 ran out with the gradient norm at "
                                            r".*try l2 > 0 \(fit.l2\), more iterations \(fit.max_iter\)"):
        res = fit_reward(mdp, demos, l2=0.0, max_iter=3)
    assert not res.converged


@pytest.mark.parametrize("state_action", [False, True])
def test_fit_reward_finite_horizon_matches_the_demonstrations_occupancy(state_action):
    from torch_aitl.fit import demo_occupancy, fit_reward

    mdp = random_mdp(S=5, A=2, gamma=1.0, seed=6)
    H = 6
    expert = soft_value_iteration(mdp, mdp.features @ torch.tensor([1.0, -1.0], dtype=D), horizon=H).policy
    demos = sample_trajectories(mdp, expert, torch.arange(5).repeat(40), horizon=H, time_indexed=True,
                                generator=torch.Generator().manual_seed(0))
    res = fit_reward(mdp, demos, horizon=H, state_action=state_action, l2=0.1 if state_action else 0.0,
                     tol=1e-6 if state_action else 1e-8)  # 1e-8: the 2-norm of the counts' gap, near round-off
    assert res.converged and res.policy.shape == (H, 5, 2)
    if not state_action:  # MCE optimality: the fitted H-step counts are the demonstrations'
        assert torch.allclose(res.mu_fit, res.mu_demo, atol=1e-8)
        assert torch.allclose(res.mu_demo, demo_occupancy(mdp, demos) @ mdp.features, atol=1e-12)
    # the infinite-horizon objective refuses gamma = 1 on this (improper) MDP
    with pytest.raises(ValueError, match="fit_reward at gamma = 1 without a horizon: the MDP is not proper"):
        fit_reward(mdp, demos)
    with pytest.raises(ValueError, match="more than horizon=3"):
        fit_reward(mdp, demos, horizon=3)
