"""The causal log-likelihood of demonstrations and its exact expectation under the expert.

Gradients are in test_gradient_check.py; here are the values."""

import math

import pytest
import torch

from torch_aitl import (
    Demonstrations,
    TabularMDP,
    causal_log_likelihood,
    discounted_feature_counts,
    expected_causal_log_likelihood,
    sample_trajectories,
    soft_value_iteration,
    value_iteration,
)


def stochastic_mdp(S=6, A=3, d=3, gamma=0.85, seed=0):
    """Random stochastic MDP whose last state is terminal (absorbing, reached with some probability)."""
    g = torch.Generator().manual_seed(seed)
    T = torch.rand(S, A, S, generator=g) ** 2
    T[:, :, S - 1] += 0.1
    T = T / T.sum(-1, keepdim=True)
    T[S - 1] = 0.0
    T[S - 1, :, S - 1] = 1.0
    term = torch.zeros(S, dtype=torch.bool)
    term[S - 1] = True
    p0 = torch.zeros(S)
    p0[: S - 1] = 1.0 / (S - 1)
    return TabularMDP(T, torch.randn(S, d, generator=g), gamma, p0, term)


def deterministic_dag_mdp(S=7, A=3, d=4, gamma=0.9, seed=0):
    """Deterministic MDP whose moves only go to higher states; the last state is terminal."""
    g = torch.Generator().manual_seed(seed)
    T = torch.zeros(S, A, S)
    for s in range(S - 1):
        for a in range(A):
            T[s, a, int(torch.randint(s + 1, S, (1,), generator=g))] = 1.0
    T[S - 1, :, S - 1] = 1.0
    term = torch.zeros(S, dtype=torch.bool)
    term[S - 1] = True
    return TabularMDP(T, torch.randn(S, d, generator=g), gamma, torch.ones(S) / S, term)


def loop_log_likelihood(log_policy, demos, gamma):
    out = []
    for n in range(len(demos)):
        total = 0.0
        for t in range(int(demos.lengths[n])):
            total += gamma**t * log_policy[int(demos.states[n, t]), int(demos.actions[n, t])].item()
        out.append(total)
    return torch.tensor(out)


def random_log_policy(S, A, seed, batch=()):
    return torch.log_softmax(torch.randn(*batch, S, A, generator=torch.Generator().manual_seed(seed)), -1)


def test_causal_log_likelihood_matches_loop():
    mdp = stochastic_mdp()
    g = torch.Generator().manual_seed(1)
    expert = torch.softmax(torch.randn(6, 3, generator=g), -1)
    demos = sample_trajectories(mdp, expert, torch.randint(0, 6, (25,), generator=g), horizon=8, generator=g)
    assert (demos.lengths < 8).any() and (demos.lengths == 8).any()  # both kinds of ending
    lp = random_log_policy(6, 3, seed=2)
    out = causal_log_likelihood(lp, demos, mdp.gamma)
    assert out.shape == (25,)
    torch.testing.assert_close(out, loop_log_likelihood(lp, demos, mdp.gamma), rtol=0, atol=1e-12)


def test_causal_log_likelihood_batched_log_policies():
    mdp = stochastic_mdp()
    g = torch.Generator().manual_seed(3)
    demos = sample_trajectories(mdp, torch.ones(6, 3) / 3, torch.randint(0, 5, (10,), generator=g), horizon=6,
                                generator=g)
    lps = random_log_policy(6, 3, seed=4, batch=(4,))
    out = causal_log_likelihood(lps, demos, mdp.gamma, batched=True)
    assert out.shape == (4, 10)
    for b in range(4):
        torch.testing.assert_close(out[b], loop_log_likelihood(lps[b], demos, mdp.gamma), rtol=0, atol=1e-12)


def test_a_time_indexed_log_policy_without_horizon_is_refused_not_read_as_a_batch():
    # (H, S, A) = (4, 6, 3) looks like 4 stationary policies: without horizon= (or batched=True)
    # it used to come back as a (4, N) table of wrong numbers.
    mdp = stochastic_mdp()
    demos = sample_trajectories(mdp, torch.ones(6, 3) / 3, torch.arange(5), horizon=4,
                                generator=torch.Generator().manual_seed(3))
    lp = random_log_policy(6, 3, seed=5, batch=(4,))
    with pytest.raises(ValueError, match=r"^log_policy: got \(4, 6, 3\), expected a stationary \(S, A\) = \(6, 3\) "
                                         r"log-policy; a time-indexed \(H, S, A\) one needs horizon=4, a batch of 4 "):
        causal_log_likelihood(lp, demos, mdp.gamma)
    with pytest.raises(ValueError, match=r"^log_policy: with horizon=4 expected .* got \(2, 4, 6, 3\)"):
        causal_log_likelihood(lp.expand(2, 4, 6, 3), demos, mdp.gamma, horizon=4)
    # read as time (each step its own slice) with horizon=, as a batch with batched=True
    timed = causal_log_likelihood(lp, demos, mdp.gamma, horizon=4)
    t = torch.arange(4).expand(5, 4)
    s, a = demos.states[:, :-1].clamp_min(0), demos.actions.clamp_min(0)
    disc = mdp.gamma ** torch.arange(4, dtype=lp.dtype)
    torch.testing.assert_close(timed, (torch.where(demos.mask, lp[t, s, a], 0.0) * disc).sum(-1), rtol=0, atol=1e-12)
    assert causal_log_likelihood(lp, demos, mdp.gamma, batched=True).shape == (4, 5)
    assert causal_log_likelihood(lp.expand(2, 4, 6, 3), demos, mdp.gamma, horizon=4, batched=True).shape == (2, 5)


def test_causal_log_likelihood_by_hand():
    # One trajectory (s, a) = (0, 1), (2, 0) then padding; log pi(1|0) = log 0.25, log pi(0|2) = log 0.5.
    log_pi = torch.log(torch.tensor([[0.75, 0.25], [0.5, 0.5], [0.5, 0.5]]))
    demos = Demonstrations(torch.tensor([[0, 2, 1, -1]]), torch.tensor([[1, 0, -1]]), torch.tensor([2]))
    out = causal_log_likelihood(log_pi, demos, 0.5)
    torch.testing.assert_close(out, torch.tensor([math.log(0.25) + 0.5 * math.log(0.5)]))


def test_padding_is_ignored_even_where_the_policy_has_log_zero():
    # Padding indexes (0, 0); a hard policy that never takes action 0 in state 0 has -inf there.
    log_pi = torch.log(torch.tensor([[0.0, 1.0], [0.5, 0.5]]))
    demos = Demonstrations(torch.tensor([[1, 0, -1]]), torch.tensor([[0, -1]]), torch.tensor([1]))
    out = causal_log_likelihood(log_pi, demos, 0.9)
    torch.testing.assert_close(out, torch.tensor([math.log(0.5)]))
    # And a real step with probability zero gives -inf, not NaN.
    bad = Demonstrations(torch.tensor([[0, 1, -1]]), torch.tensor([[0, -1]]), torch.tensor([1]))
    assert causal_log_likelihood(log_pi, bad, 0.9).item() == -math.inf


def test_hard_policy_likelihood_of_its_own_trajectories_is_finite():
    mdp = stochastic_mdp(seed=5)
    r = torch.randn(6, generator=torch.Generator().manual_seed(6))
    hard = value_iteration(mdp, r)
    demos = sample_trajectories(mdp, hard.policy, torch.arange(6).repeat(4), horizon=5,
                                generator=torch.Generator().manual_seed(7))
    out = causal_log_likelihood(hard.log_policy, demos, mdp.gamma)
    # No ties in a random MDP: every step has probability one.
    torch.testing.assert_close(out, torch.zeros(24), rtol=0, atol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_loglik_telescopes_for_deterministic_transitions(seed):
    # L(xi) = <lambda, mu^xi> - V_soft(s_0) when the trajectory ends in the terminal state.
    mdp = deterministic_dag_mdp(seed=seed)
    lam = torch.randn(4, generator=torch.Generator().manual_seed(10 + seed))
    res = soft_value_iteration(mdp, lam @ mdp.features_masked.T)
    g = torch.Generator().manual_seed(20 + seed)
    pi = torch.softmax(torch.randn(7, 3, generator=g), -1)  # any behaviour policy will do
    demos = sample_trajectories(mdp, pi, torch.arange(6).repeat(3), horizon=7, generator=g)
    assert mdp.terminal[demos.states[torch.arange(18), demos.lengths]].all()
    L = causal_log_likelihood(res.log_policy, demos, mdp.gamma)
    closed = discounted_feature_counts(mdp, demos) @ lam - res.V[demos.start_states]
    torch.testing.assert_close(L, closed, rtol=0, atol=1e-10)


# ------------------------------------------------------------------------- expected version


def loop_occupancy(mdp, policy, start, steps=250):
    """sum_tau gamma^tau P(s_tau = s), by pushing a distribution forward with loops (terminals absorb)."""
    S, A = mdp.num_states, mdp.num_actions
    T, term = mdp.transitions.tolist(), mdp.terminal.tolist()
    dist, rho = list(start), [0.0] * S
    for tau in range(steps):
        nxt = [0.0] * S
        for s in range(S):
            if term[s]:
                continue
            rho[s] += mdp.gamma**tau * dist[s]
            for a in range(A):
                for t in range(S):
                    nxt[t] += dist[s] * policy[s][a] * T[s][a][t]
        dist = nxt
    return rho


@pytest.mark.parametrize("s0", [0, 3])
def test_expected_loglik_matches_loop(s0):
    mdp = stochastic_mdp(seed=8)
    expert = torch.softmax(torch.randn(6, 3, generator=torch.Generator().manual_seed(9)), -1)
    lp = random_log_policy(6, 3, seed=10)
    start = torch.zeros(6)
    start[s0] = 1.0
    rho = loop_occupancy(mdp, expert.tolist(), start.tolist())
    ref = sum(rho[s] * expert[s, a].item() * lp[s, a].item() for s in range(6) for a in range(3))
    out = expected_causal_log_likelihood(mdp, lp, expert, start)
    assert out.shape == ()
    assert abs(out.item() - ref) < 1e-10


def test_expected_loglik_matches_monte_carlo():
    mdp = stochastic_mdp(seed=11, gamma=0.75)
    g = torch.Generator().manual_seed(12)
    expert = torch.softmax(torch.randn(6, 3, generator=g), -1)
    lp = random_log_policy(6, 3, seed=13)
    n = 8000
    # gamma^60 ~ 3e-8: the truncation is invisible next to the sampling error.
    demos = sample_trajectories(mdp, expert, torch.full((n,), 1), horizon=60, generator=g)
    L = causal_log_likelihood(lp, demos, mdp.gamma)
    start = torch.zeros(6)
    start[1] = 1.0
    exact = expected_causal_log_likelihood(mdp, lp, expert, start).item()
    se = L.std().item() / math.sqrt(n)
    assert se > 1e-3
    assert abs(L.mean().item() - exact) <= 5 * se


def test_expected_loglik_batched_and_start_distribution():
    mdp = stochastic_mdp(seed=14)
    expert = torch.softmax(torch.randn(6, 3, generator=torch.Generator().manual_seed(15)), -1)
    lps = random_log_policy(6, 3, seed=16, batch=(3,))
    start = torch.softmax(torch.randn(6, generator=torch.Generator().manual_seed(17)), -1)
    out = expected_causal_log_likelihood(mdp, lps, expert, start)
    assert out.shape == (3,)
    eye = torch.eye(6)
    for b in range(3):
        # Linear in the start distribution.
        per_state = torch.stack([expected_causal_log_likelihood(mdp, lps[b], expert, eye[s]) for s in range(6)])
        torch.testing.assert_close(out[b], start @ per_state, rtol=0, atol=1e-10)


def test_expected_loglik_is_maximised_by_the_expert_itself():
    # Gibbs' inequality state by state: sum_a pi^E log pi <= sum_a pi^E log pi^E.
    mdp = stochastic_mdp(seed=18)
    expert = torch.softmax(2 * torch.randn(6, 3, generator=torch.Generator().manual_seed(19)), -1)
    start = mdp.initial
    best = expected_causal_log_likelihood(mdp, expert.log(), expert, start)
    for seed in range(5):
        other = expected_causal_log_likelihood(mdp, random_log_policy(6, 3, seed=100 + seed), expert, start)
        assert other < best


def test_expected_loglik_ignores_actions_the_expert_never_takes():
    mdp = stochastic_mdp(seed=20)
    expert = torch.zeros(6, 3)
    expert[:, 1] = 1.0  # always action 1
    lp = torch.log(torch.tensor([[0.0, 0.5, 0.5]] * 6))  # -inf where the expert never acts
    start = torch.zeros(6)
    start[0] = 1.0
    out = expected_causal_log_likelihood(mdp, lp, expert, start)
    rho = loop_occupancy(mdp, expert.tolist(), start.tolist())
    torch.testing.assert_close(out, torch.tensor(sum(rho) * math.log(0.5)), rtol=0, atol=1e-10)
