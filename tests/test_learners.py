"""The linear MCE-IRL learners: projection, schedules, Algorithm 2 step, batch MCE-IRL."""

import math

import pytest
import torch

from torch_aitl import feature_expectations, soft_value_iteration
from torch_aitl.envs import make_car_world
from torch_aitl.learners import (
    SequentialMCEIRL,
    batch_mce_irl,
    batch_mce_irl_lbfgs,
    learning_rate,
    mce_log_likelihood,
    policy_stats,
    project_ball,
)


def test_project_ball_keeps_norm_within_radius_and_leaves_inside_points():
    gen = torch.Generator().manual_seed(0)
    lam = 10 * torch.randn(50, 7, generator=gen)
    out = project_ball(lam, 3.0)
    assert (out.norm(dim=-1) <= 3.0 + 1e-12).all()
    inside = lam.norm(dim=-1) <= 3.0
    torch.testing.assert_close(out[inside], lam[inside])
    # Outside points go to the boundary along their own direction.
    outside = ~inside
    torch.testing.assert_close(out[outside].norm(dim=-1), torch.full((int(outside.sum()),), 3.0))
    cos = torch.nn.functional.cosine_similarity(out[outside], lam[outside], dim=-1)
    torch.testing.assert_close(cos, torch.ones_like(cos))


def test_learning_rate_schedules():
    assert learning_rate("constant", 0.5, 9) == 0.5
    assert learning_rate("inv_sqrt", 0.5, 9) == pytest.approx(0.5 / 3)
    assert learning_rate("inv_t", 0.5, 4) == pytest.approx(0.125)
    with pytest.raises(ValueError, match="learner.schedule"):
        learning_rate("cosine", 0.5, 1)


def test_sequential_step_is_projected_gradient_step_per_run():
    world = make_car_world(seed=1)
    mdp = world.mdp
    gen = torch.Generator().manual_seed(2)
    lam1 = torch.randn(3, 10, generator=gen)
    learner = SequentialMCEIRL(mdp, lam1, eta=0.7, schedule="inv_sqrt", radius=2.5)
    lam_t = learner.params.clone()
    starts = world.start_states[torch.tensor([0, 4, 7])]
    mu_xi = torch.rand(3, 10, generator=gen) * 5
    iterates = []
    for _ in range(2):
        learner.step(starts, mu_xi)
        iterates.append(learner.params.clone())
    # Reference: the same two steps, one run at a time, written out.
    for r in range(3):
        lam = lam_t[r]
        for t in (1, 2):
            pol = soft_value_iteration(mdp, lam @ mdp.features_masked.T).policy
            g = feature_expectations(mdp, pol)[starts[r]] - mu_xi[r]
            lam = lam - 0.7 / math.sqrt(t) * g
            lam = lam * min(1.0, 2.5 / float(lam.norm()))
        torch.testing.assert_close(learner.params[r], lam)
    assert learner.t == 3
    # Algorithm 3's output is the mean of the iterates lambda_2, lambda_3 (not of lambda_1).
    torch.testing.assert_close(learner.averaged_params(), torch.stack(iterates).mean(0))
    ref = soft_value_iteration(mdp, torch.stack(iterates).mean(0) @ mdp.features_masked.T).policy
    torch.testing.assert_close(learner.output_policy(averaged=True), ref)


def test_policy_stats_value_matches_mu_for_linear_reward():
    world = make_car_world(seed=0)
    lam = torch.randn(2, 10, generator=torch.Generator().manual_seed(0))
    st = policy_stats(world.mdp, lam @ world.mdp.features_masked.T, world.reward())
    torch.testing.assert_close(st.value, st.mu @ world.true_weights)


def test_batch_mce_irl_lbfgs_recovers_expert_policy_on_its_tasks():
    world = make_car_world(seed=0)
    mdp = world.mdp
    lam_true = 5 * world.true_weights
    expert = soft_value_iteration(mdp, world.reward(lam_true)).policy
    starts = world.start_states[:4]
    mu_e = feature_expectations(mdp, expert)[starts]
    lam = batch_mce_irl_lbfgs(mdp, mu_e, starts)
    pol = soft_value_iteration(mdp, world.reward(lam)).policy
    mu = feature_expectations(mdp, pol)[starts]
    assert (mu - mu_e).abs().max() < 1e-6
    # Never-seen skills stay untouched: features absent from T0-T3 (grass, ped, HOV, ped1) keep weight 0.
    assert lam[[2, 4, 5, 7]].abs().max() < 1e-12


def test_batch_gradient_ascent_increases_log_likelihood_monotonically():
    world = make_car_world(seed=0)
    mdp = world.mdp
    expert = soft_value_iteration(mdp, world.reward(5 * world.true_weights)).policy
    mu_e = feature_expectations(mdp, expert)[world.start_states]
    w = torch.full((8,), 1 / 8)
    lls = []
    lam = torch.zeros(10)
    for _ in range(4):
        lam = batch_mce_irl(mdp, mu_e, world.start_states, lam0=lam, lr=0.3, iters=5)
        lls.append(float(mce_log_likelihood(mdp, lam, mu_e, world.start_states, w)))
    assert all(b > a for a, b in zip(lls, lls[1:]))


def test_learner_rejects_bad_eta_and_schedule():
    mdp = make_car_world().mdp
    with pytest.raises(ValueError, match="learner.eta"):
        SequentialMCEIRL(mdp, torch.zeros(1, 10), eta=-1.0)
    with pytest.raises(ValueError, match="learner.schedule"):
        SequentialMCEIRL(mdp, torch.zeros(1, 10), eta=1.0, schedule="warp")


def test_every_learner_kind_refreshes_in_one_batch_with_the_same_numbers_as_alone():
    from torch_aitl.learners import NeuralMCEIRL, refresh_together
    from torch_aitl.rewards import FunctionalReward, make_reward_model

    world = make_car_world(seed=0)
    mdp = world.mdp
    fn = FunctionalReward(make_reward_model({"_target_": "torch_aitl.rewards.MLPReward", "hidden": [4]},
                                            mdp.num_features, seed=1), mdp)
    g = torch.Generator().manual_seed(3)

    def pair():
        lin = SequentialMCEIRL(mdp, torch.randn(2, 10, generator=torch.Generator().manual_seed(4)), eta=0.5,
                               eval_reward=world.reward())
        neu = NeuralMCEIRL(mdp, fn, fn.theta0 + 0.3 * torch.randn(3, fn.num_params, generator=torch.Generator().manual_seed(5)),
                           eta=0.1, eval_reward=world.reward())
        return lin, neu

    starts = world.start_states[[0, 5]]
    mu_xi = torch.rand(2, 10, generator=g)
    rho_xi = torch.rand(3, mdp.num_states, generator=g) * mdp.nonterminal
    alone, together = pair(), pair()
    alone[0].step(starts, mu_xi)
    alone[1].step(world.start_states[[1, 2, 7]], rho_xi=rho_xi)
    together[0].update(starts, mu_xi)
    together[1].update(world.start_states[[1, 2, 7]], rho_xi=rho_xi)
    assert together[0].refreshes_with(together[1])  # same MDP and evaluation reward: one batch
    refresh_together(list(together))
    for a, b in zip(alone, together):
        torch.testing.assert_close(b.stats.policy, a.stats.policy, atol=1e-12, rtol=0)
        torch.testing.assert_close(b.stats.value, a.stats.value, atol=1e-12, rtol=0)
        torch.testing.assert_close(b.params, a.params, atol=0, rtol=0)


# ------------------------------------------------------- warm-started soft VI on MDPs with cycles


def _cyclic_world(S=40, seed=0):
    """A random sparse MDP with cycles and no terminal state (soft VI by Newton), and a reward to report."""
    from conftest import random_mdp

    mdp = random_mdp(S=S, A=3, d=4, gamma=0.95, seed=seed, sparse=True)
    return mdp, mdp.features_masked @ torch.tensor([1.0, -0.5, 0.3, 0.2])


def _counting_soft_vi(monkeypatch):
    """Record the Bellman backups of every soft VI the learners run."""
    return _recording_soft_vi(monkeypatch, lambda out: out.iterations)


def _recording_soft_vi(monkeypatch, what):
    """Record ``what(result)`` of every soft VI the learners run."""
    import torch_aitl.learners as learners

    seen = []
    solve = learners.soft_value_iteration

    def counted(*args, **kwargs):
        out = solve(*args, **kwargs)
        seen.append(what(out))
        return out

    monkeypatch.setattr(learners, "soft_value_iteration", counted)
    return seen


def _factorisations(out, runs):
    """Matrices ``I - gamma P_pi`` a soft VI factorised: a batched Newton step factorises every run's."""
    return out.factorisations if out.factorisations is not None else out.newton_steps * runs


def _choices(mdp, steps, R, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randint(0, mdp.num_states, (R,), generator=g), 5 * torch.rand(R, mdp.num_features, generator=g))
            for _ in range(steps)]


def test_warm_started_learner_equals_cold_started_within_tolerance_in_fewer_factorisations(monkeypatch):
    """Each refresh starts soft VI from the last values extrapolated by mu (dV/dlambda) and reuses
    the last refresh's factorisations: the same policies and feature expectations as solving from
    scratch, to the solver's tolerance, with far fewer factorisations of ``I - gamma P_pi``."""
    mdp, r_eval = _cyclic_world()
    R = 3
    made = _recording_soft_vi(monkeypatch, lambda out: _factorisations(out, R))
    learner = SequentialMCEIRL(mdp, torch.zeros(R, 4), eta=0.05, eval_reward=r_eval)
    warm_made = cold_made = 0
    for starts, mu_xi in _choices(mdp, 12, R):
        made.clear()
        learner.step(starts, mu_xi)
        assert learner.stats.factors is not None and len(made) == 1
        warm_made += sum(made)
        made.clear()
        cold = policy_stats(mdp, learner.reward(), r_eval)
        cold_made += sum(made)
        torch.testing.assert_close(learner.stats.policy, cold.policy, rtol=0, atol=1e-10)
        torch.testing.assert_close(learner.stats.mu, cold.mu, rtol=1e-9, atol=0)
        torch.testing.assert_close(learner.stats.value, cold.value, rtol=1e-9, atol=0)
        torch.testing.assert_close(learner.stats.V, cold.V, rtol=1e-11, atol=0)
    assert warm_made < cold_made / 2, (warm_made, cold_made)


def test_a_resumed_cyclic_learner_continues_bit_for_bit(tmp_path, monkeypatch):
    """The warm start travels in the state dict: a learner loaded from it (through torch.save and a
    weights-only load, as checkpoints are) re-solves from the saved values, gets them back
    unchanged without one Newton step, and continues exactly as the uninterrupted learner."""
    mdp, r_eval = _cyclic_world(seed=2)
    choices = _choices(mdp, 8, 2, seed=3)
    lam1 = torch.randn(2, 4, generator=torch.Generator().manual_seed(4))
    full = SequentialMCEIRL(mdp, lam1, eta=0.05, eval_reward=r_eval)
    cut = SequentialMCEIRL(mdp, lam1, eta=0.05, eval_reward=r_eval)
    for i, (starts, mu_xi) in enumerate(choices):
        full.step(starts, mu_xi)
        if i < 4:
            cut.step(starts, mu_xi)
    state = cut.state_dict()
    assert set(state) == {"lam", "lam_sum", "t", "V"}
    torch.save(state, tmp_path / "learner.pt")
    state = torch.load(tmp_path / "learner.pt", weights_only=True)
    backups = _counting_soft_vi(monkeypatch)
    resumed = SequentialMCEIRL(mdp, lam1, eta=0.05, eval_reward=r_eval)
    backups.clear()
    resumed.load_state_dict(state)
    assert backups == [1]  # one backup: the saved values already solve the saved parameters
    for k in ("policy", "mu", "value", "V"):
        assert torch.equal(getattr(resumed.stats, k), getattr(cut.stats, k)), k
    for starts, mu_xi in choices[4:]:
        resumed.step(starts, mu_xi)
    assert torch.equal(resumed.lam, full.lam) and torch.equal(resumed.lam_sum, full.lam_sum)
    for k in ("policy", "mu", "value", "V"):
        assert torch.equal(getattr(resumed.stats, k), getattr(full.stats, k)), k


def test_on_the_car_world_nothing_is_warm_started_or_saved():
    """Bounded depth: the solve is exact from nothing, so there is no warm start and the state dict
    (checkpoints) is what it was."""
    world = make_car_world(seed=0)
    learner = SequentialMCEIRL(world.mdp, torch.zeros(2, 10), eta=0.5, eval_reward=world.reward())
    learner.step(world.start_states[[0, 3]], torch.rand(2, 10))
    assert learner.stats.V is None and learner.warm_start() is None
    assert set(learner.state_dict()) == {"lam", "lam_sum", "t"}


def test_linear_warm_start_round_trips_and_matches_cold_solves():
    from torch_aitl.learners import LinearWarmStart

    mdp, _ = _cyclic_world(seed=5)
    solve = LinearWarmStart(mdp)
    lam = torch.randn(2, 4, generator=torch.Generator().manual_seed(6))
    for _ in range(3):
        lam = lam + 0.05 * torch.randn(2, 4, generator=torch.Generator().manual_seed(7))
        st = solve(lam)
        torch.testing.assert_close(st.mu, policy_stats(mdp, lam @ mdp.features_masked.T).mu, rtol=1e-9, atol=0)
    again = LinearWarmStart(mdp)
    again.load_state_dict(solve.state_dict())
    nxt = lam + 0.01
    assert torch.equal(again(nxt).mu, solve(nxt).mu)


def _grid(n=8, gamma=0.95):
    """A slippery gridworld (cycles everywhere) and a reward to report."""
    from torch_aitl.envs.gridworld import make_gridworld

    mdp = make_gridworld(n, num_features=4, gamma=gamma, seed=3).mdp
    return mdp, mdp.features_masked @ torch.tensor([1.0, -0.5, 0.3, 0.2], dtype=mdp.dtype)


@pytest.mark.parametrize("solver", ["auto", "dense", "splu", "gmres"])
def test_kept_factorisations_agree_with_cold_dense_solves_over_a_50_step_teaching_run(solver):
    """Every refresh of a 50-step run, whichever solver carries it (dense LU and SuperLU keep their
    factorisations across refreshes, GMRES keeps none), equals a cold dense solve of the same
    reward from nothing to 1e-10: values, policy, mu and value. And a learner that keeps nothing
    (``reuse=False``, the previous method) takes the same steps."""
    mdp, r_eval = _grid()
    R = 3
    lam1 = torch.randn(R, 4, dtype=mdp.dtype, generator=torch.Generator().manual_seed(8))
    warm = SequentialMCEIRL(mdp, lam1, eta=0.1, eval_reward=r_eval, solver=solver, reuse="always")
    cold = SequentialMCEIRL(mdp, lam1, eta=0.1, eval_reward=r_eval, reuse=False)
    for starts, mu_xi in _choices(mdp, 50, R, seed=9):
        warm.step(starts, mu_xi)
        cold.step(starts, mu_xi)
        assert (warm.stats.factors is not None) == (solver != "gmres")
        ref = policy_stats(mdp, warm.reward(), r_eval, method="dense", reuse=False)
        for k in ("V", "policy", "mu", "value"):
            torch.testing.assert_close(getattr(warm.stats, k), getattr(ref, k), rtol=0, atol=1e-10, msg=k)
    torch.testing.assert_close(warm.lam, cold.lam, rtol=0, atol=1e-10)


def test_kept_factorisations_reach_far_rewards_and_refresh_together_as_alone():
    """A kept factorisation far from the new policy (a big parameter jump) is replaced, not trusted:
    the answer is still the cold one. Two learners refreshed as one batch get what each gets alone."""
    from torch_aitl.learners import refresh_together

    mdp, r_eval = _grid(gamma=0.99)
    a = SequentialMCEIRL(mdp, torch.zeros(2, 4, dtype=mdp.dtype), eta=0.5, eval_reward=r_eval)
    b = SequentialMCEIRL(mdp, torch.ones(3, 4, dtype=mdp.dtype), eta=0.5, eval_reward=r_eval)
    alone = [SequentialMCEIRL(mdp, x.lam.clone(), eta=0.5, eval_reward=r_eval) for x in (a, b)]
    for t, ((sa, ma), (sb, mb)) in enumerate(zip(_choices(mdp, 6, 2, seed=1), _choices(mdp, 6, 3, seed=2))):
        scale = 20.0 if t == 3 else 1.0  # one far jump
        for learner, s, m in ((a, sa, ma), (b, sb, mb)):
            learner.update(s, scale * m)
        for learner, s, m in zip(alone, (sa, sb), (ma, mb)):
            learner.step(s, scale * m)
        refresh_together([a, b])
        for together, single in zip((a, b), alone):
            ref = policy_stats(mdp, together.reward(), r_eval, method="dense", reuse=False)
            for k in ("V", "mu", "value"):
                torch.testing.assert_close(getattr(together.stats, k), getattr(ref, k), rtol=0, atol=1e-10, msg=k)
                torch.testing.assert_close(getattr(together.stats, k), getattr(single.stats, k), rtol=0, atol=1e-10)


@pytest.mark.parametrize("solver", ["dense", "splu"])
def test_a_resumed_learner_with_kept_factorisations_continues_bit_for_bit(tmp_path, solver):
    """The kept factorisations are those of the last refresh's final policy, which the saved values
    give back: a learner loaded from its state dict (values only) continues exactly as the
    uninterrupted one, with either kept solver."""
    mdp, r_eval = _grid()
    choices = _choices(mdp, 10, 2, seed=4)
    lam1 = torch.randn(2, 4, dtype=mdp.dtype, generator=torch.Generator().manual_seed(5))
    full = SequentialMCEIRL(mdp, lam1, eta=0.1, eval_reward=r_eval, solver=solver, reuse="always")
    for starts, mu_xi in choices[:5]:
        full.step(starts, mu_xi)
    torch.save(full.state_dict(), tmp_path / "learner.pt")
    saved = {k: getattr(full.stats, k).clone() for k in ("policy", "mu", "value", "V")}
    saved_factors = full.stats.factors.policy.clone()
    for starts, mu_xi in choices[5:]:
        full.step(starts, mu_xi)
    resumed = SequentialMCEIRL(mdp, lam1, eta=0.1, eval_reward=r_eval, solver=solver, reuse="always")
    resumed.load_state_dict(torch.load(tmp_path / "learner.pt", weights_only=True))
    assert resumed.stats.factors.method == solver and torch.equal(resumed.stats.factors.policy, saved_factors)
    for k in ("policy", "mu", "value", "V"):
        assert torch.equal(getattr(resumed.stats, k), saved[k]), k
    for starts, mu_xi in choices[5:]:
        resumed.step(starts, mu_xi)
    assert torch.equal(resumed.lam, full.lam)
    for k in ("policy", "mu", "value", "V"):
        assert torch.equal(getattr(resumed.stats, k), getattr(full.stats, k)), k


# ------------------------------------------------------------------------------ the one loop


def _likelihood_problem(seed=0):
    from conftest import random_mdp

    mdp = random_mdp(S=8, A=3, d=4, gamma=0.9, seed=seed)
    lam_true = torch.tensor([1.0, -0.5, 0.3, 0.8], dtype=mdp.dtype)
    starts = torch.arange(8)
    mu = feature_expectations(mdp, soft_value_iteration(mdp, mdp.features @ lam_true).policy)[starts]
    w = torch.full((8,), 1 / 8, dtype=mdp.dtype)
    return lambda lam: -mce_log_likelihood(mdp, lam, mu, starts, w), mdp


def test_maximise_steps_lbfgs_one_iteration_at_a_time_as_one_long_call_would():
    """Each iteration of the loop is one step() of torch.optim.LBFGS with its memory kept: after k
    iterations the parameters are those of one call of k iterations, line searches included
    (a step() of one iteration bounds its line search by max_eval: left at its default, 1, the
    search would get a single trial and stall)."""
    from torch_aitl.learners import LBFGS_OPTIONS, autograd_loss, maximise

    def loss(x):  # Rosenbrock's valley: its line searches need several trials
        return (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2

    x0 = torch.tensor([-1.2, 1.0], dtype=torch.float64)
    for k in (1, 3, 8, 20):
        x = x0.clone().requires_grad_()
        opt = torch.optim.LBFGS([x], lr=1.0, max_iter=k, max_eval=100 * k, tolerance_grad=0.0, tolerance_change=0.0,
                                **LBFGS_OPTIONS)

        def closure():
            opt.zero_grad()
            value = loss(x)
            value.backward()
            return value

        opt.step(closure)
        fit = maximise(autograd_loss(loss), x0, optimizer="lbfgs", max_iter=k, tol=1e-300)
        assert fit.iterations == k and fit.stopped == "max_iter" and len(fit.history) == k + 1
        torch.testing.assert_close(fit.params, x.detach(), atol=1e-12, rtol=0)
    fit = maximise(autograd_loss(loss), x0, optimizer="lbfgs", tol=1e-8)
    assert fit.converged and fit.stopped == "converged" and fit.iterations < 60
    torch.testing.assert_close(fit.params, torch.ones(2, dtype=torch.float64), atol=1e-8, rtol=0)
    likelihood, mdp = _likelihood_problem()
    fit = maximise(autograd_loss(likelihood), torch.zeros(4, dtype=mdp.dtype), optimizer="lbfgs", tol=1e-8)
    assert fit.converged and fit.iterations < 30


def test_maximise_steps_runs_with_adam_and_sgd_as_separate_fits_and_stops_on_divergence():
    from torch_aitl.learners import autograd_loss, maximise

    losses = [_likelihood_problem(seed)[0] for seed in (0, 1, 2)]
    x0 = torch.randn(3, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def together(theta):
        value = sum(f(t) for f, t in zip(losses, theta))
        return autograd_loss(lambda th: sum(f(t) for f, t in zip(losses, th)))(theta)[:2] + ({"loss": float(value)},)

    for optimizer in ("adam", "sgd"):
        both = maximise(together, x0, optimizer=optimizer, lr=0.05, max_iter=20)
        alone = torch.stack([maximise(autograd_loss(f), x, optimizer=optimizer, lr=0.05, max_iter=20).params
                             for f, x in zip(losses, x0)])
        torch.testing.assert_close(both.params, alone, atol=1e-12, rtol=0)
        assert [r["iteration"] for r in both.history] == list(range(21)) and "loss" in both.history[0]
    # a likelihood without a finite maximiser: the parameters' norm passes the bound
    unbounded = maximise(autograd_loss(lambda x: -(x * 1e3).sum()), torch.zeros(2), optimizer="sgd", lr=1e3,
                         max_iter=100)
    assert unbounded.stopped == "diverged" and not unbounded.converged and unbounded.iterations < 100
    with pytest.raises(ValueError, match="one run at a time"):
        maximise(autograd_loss(losses[0]), x0, optimizer="lbfgs")
    with pytest.raises(ValueError, match="optimizer: unknown 'newton'"):
        maximise(autograd_loss(losses[0]), x0[0], optimizer="newton")
