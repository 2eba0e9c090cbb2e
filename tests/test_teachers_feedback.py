"""The assistive teacher with limited feedback (teacher.feedback=rollouts): a slow reference loop, batched ==
one at a time, exact resume, it reads only the learner's policy, and its eta estimate follows the learner's."""

import math
from types import SimpleNamespace

import pytest
import torch

from torch_aitl import RunStreams, SequentialMCEIRL, TeachingContext, make_target, make_teacher
from torch_aitl.config import ConfigError, load_config
from torch_aitl.demonstrations import inverse_cdf, sample_trajectories
from torch_aitl.experiment import build_experiment
from torch_aitl.learners import learning_rate, policy_stats, project_ball
from torch_aitl.teachers import AssistiveTeacher, LimitedFeedbackTeacher

from test_experiment import _TinyWorld

OPTS = dict(demos_per_start=2, include_expected=True, rollouts=3, forget=0.5, fit_iters=4, init_iters=6,
            fit_lr=0.3, eta0=0.4)


def _features(mdp, states):
    """``sum_tau gamma^tau phi(s_tau)`` of one trajectory, the slow way."""
    return sum(mdp.gamma**tau * mdp.features_masked[s] for tau, s in enumerate(states))


def _reference_run(world, target, lam1, r, steps, *, eta, schedule, radius, opts):
    """One run taught by the limited-feedback teacher written as plain loops: every rollout kept in a
    list with its weight forget^age, the likelihood's gradient summed rollout by rollout, eta by its
    least-squares formula, the argmin of (6) by brute force. Returns the starts, lambda_hat and eta_hat."""
    mdp, K, H = world.mdp, torch.arange(6), world.horizon
    M, n, rho = opts["demos_per_start"], opts["rollouts"], opts["forget"]
    streams = RunStreams(0, [r])
    u = streams.uniform(len(K) * M, H, 2)[0]  # the pool, as the teacher draws it
    pool = []
    for j, s in enumerate(K.repeat_interleave(M).tolist()):
        demo = sample_trajectories(mdp, target.expert_policy, torch.tensor([s]), horizon=H, uniforms=u[j:j + 1])
        pool.append((s, _features(mdp, demo.states[0, :int(demo.lengths[0])].tolist())))
    pool += [(s, target.mu_expert[s]) for s in K.tolist()]  # include_expected
    learner = SequentialMCEIRL(mdp, lam1[None], eta=eta, schedule=schedule, radius=radius)
    seen = []  # (weight, feature counts, start state)
    lam_hat, eta_hat, num, den, prev = None, opts["eta0"], 0.0, 0.0, None
    picks = []
    for t in range(1, steps + 1):
        seen = [(w * rho, mu, s) for w, mu, s in seen]
        ur = streams.uniform(n, 1 + 2 * H)[0]
        for i in range(n):
            s0 = inverse_cdf(mdp.initial[None], ur[i, :1])
            demo = sample_trajectories(mdp, learner.stats.policy, s0, horizon=H, uniforms=ur[i, 1:].reshape(1, H, 2))
            seen.append((1.0, _features(mdp, demo.states[0, :int(demo.lengths[0])].tolist()), int(s0)))
        total = sum(w for w, _, _ in seen)

        def fit(lam, iters):
            for _ in range(iters):
                mu_pi = policy_stats(mdp, lam @ mdp.features_masked.T).mu[0]
                grad = sum(w * (mu - mu_pi[s]) for w, mu, s in seen) / total
                lam = project_ball(lam + opts["fit_lr"] * grad, radius)
            return lam

        if lam_hat is None:
            lam = fit(torch.zeros(1, mdp.num_features, dtype=mdp.dtype), opts["init_iters"])
        else:
            f = learning_rate(schedule, 1.0, prev[0])
            pred = lam_hat - eta_hat * f * prev[1]
            lam = fit(project_ball(pred, radius), opts["fit_iters"])
            if float(pred.norm()) < radius:
                num -= f * float((lam - lam_hat) @ prev[1][0])
                den += f**2 * float(prev[1][0] @ prev[1][0])
                eta_hat = min(max(num / den, opts["eta0"] / 100), 100 * opts["eta0"])
        lam_hat = lam
        mu_hat = policy_stats(mdp, lam @ mdp.features_masked.T).mu[0]
        e = eta_hat * learning_rate(schedule, 1.0, t)
        gap = (lam - target.lam_star)[0]
        scores = [float(e**2 * (mu_hat[s] - mu) @ (mu_hat[s] - mu) - 2 * e * gap @ (mu_hat[s] - mu)) for s, mu in pool]
        best = min(range(len(pool)), key=lambda j: scores[j])
        s, mu_xi = pool[best]
        picks.append(s)
        prev = (t, (mu_hat[s] - mu_xi)[None])
        learner.step(torch.tensor([s]), mu_xi[None])
    return picks, lam_hat[0], eta_hat


def test_matches_a_slow_reference_loop_on_a_world_known_only_by_the_protocol():
    world = _TinyWorld()
    mdp = world.mdp
    target = make_target(mdp, world.true_weights, scale=2.0)
    lam1 = torch.tensor([[0.3, 0.1, -0.2], [-0.5, 0.4, 0.0], [0.0, 0.0, 0.0]])
    steps, radius = 5, 1.5  # a small Omega, so that projected steps are left out of eta's estimate
    learner = SequentialMCEIRL(mdp, lam1, eta=0.6, schedule="inv_sqrt", radius=radius)
    ctx = TeachingContext(mdp, target, torch.arange(6), world.horizon, steps, RunStreams(0, range(3)))
    teacher = make_teacher("assistive", ctx, feedback="rollouts", **OPTS)
    assert isinstance(teacher, LimitedFeedbackTeacher)
    starts = []
    for t in range(1, steps + 1):
        choice = teacher.choose(learner, t)
        starts.append(choice.starts)
        learner.step(choice.starts, choice.mu_xi)
    starts = torch.stack(starts)
    for r in range(3):
        picks, lam_hat, eta_hat = _reference_run(world, target, lam1[r], r, steps, eta=0.6, schedule="inv_sqrt",
                                                 radius=radius, opts=OPTS)
        assert starts[:, r].tolist() == picks
        torch.testing.assert_close(teacher.lam_hat[r], lam_hat)
        assert float(teacher.eta_hat[r]) == pytest.approx(eta_hat, rel=1e-9)


def _cfg(**teacher):
    return {"steps": 6, "runs": 3, "seed": 1, "learner": {"init": {"method": "gradient", "iters": 20}},
            "teacher": {"name": "assistive", "feedback": "rollouts", "rollouts": 2, "demos_per_start": 2, **teacher}}


def _resumed(exp, cfg, tmp_path):
    """A new experiment of ``cfg`` loaded from ``exp``'s state as a checkpoint holds it
    (checkpoints.save_checkpoint: learner, teacher and the run streams' states, saved and loaded with
    ``weights_only=True``: tensors and ints only)."""
    state = (exp.learner.state_dict(), exp.teacher.state_dict(), exp.teacher.ctx.streams.state_dict(), exp.t)
    torch.save(state, tmp_path / "state.pt")
    state = torch.load(tmp_path / "state.pt", weights_only=True)
    resumed = build_experiment(cfg)
    resumed.learner.load_state_dict(state[0])
    resumed.teacher.load_state_dict(state[1])
    resumed.teacher.ctx.streams.load_state_dict(state[2])
    resumed.t = state[3]
    return resumed


def test_batched_runs_equal_one_at_a_time_runs():
    batched = build_experiment(_cfg()).run()
    single = build_experiment(_cfg(), run_ids=[1]).run()
    assert torch.equal(torch.stack(single.tasks)[:, 0], torch.stack(batched.tasks)[:, 1])
    for k in ("eta_hat", "lambda_hat_dist"):
        torch.testing.assert_close(torch.stack(single.extras[k])[:, 0], torch.stack(batched.extras[k])[:, 1])


def test_resume_from_state_dicts_continues_exactly(tmp_path):
    full = build_experiment(_cfg())
    rows = [full.step() for _ in range(6)]
    first = build_experiment(_cfg())
    for _ in range(3):
        first.step()
    resumed = _resumed(first, _cfg(), tmp_path)
    for t in range(3, 6):
        row = resumed.step()
        assert torch.equal(row["task"], rows[t]["task"])
        torch.testing.assert_close(row["lambda_dist"], rows[t]["lambda_dist"], rtol=0, atol=0)
        torch.testing.assert_close(row["eta_hat"], rows[t]["eta_hat"], rtol=0, atol=0)


def test_reads_only_the_learners_policy_schedule_radius_and_step():
    exp = build_experiment(_cfg())
    L = exp.learner
    seen = SimpleNamespace(stats=SimpleNamespace(policy=L.stats.policy), schedule=L.schedule, radius=L.radius, t=L.t)
    a = exp.teacher.choose(seen, 1)  # no params, no eta, no mu: an AttributeError otherwise
    b = build_experiment(_cfg()).teacher.choose(L, 1)
    assert torch.equal(a.starts, b.starts) and torch.equal(a.mu_xi, b.mu_xi)


@pytest.mark.parametrize("eta, lo, hi", [(0.2, 0.1, 0.35), (1.0, 0.7, 1.3)])
def test_eta_estimate_moves_from_its_prior_to_the_learners_eta(eta, lo, hi):
    cfg = {"steps": 30, "runs": 4, "seed": 1, "learner": {"eta": eta},
           "teacher": {"name": "assistive", "feedback": "rollouts", "rollouts": 64, "eta0": 0.5}}
    hist = build_experiment(cfg).run()
    assert lo < float(torch.stack(hist.extras["eta_hat"])[-1].mean()) < hi


def test_omniscient_is_the_default_and_bad_options_are_named():
    c = load_config({"teacher": {"name": "assistive"}})
    assert c.teacher.feedback == "omniscient"
    ctx = build_experiment(_cfg()).teacher.ctx
    assert type(make_teacher("assistive", ctx, **c.teacher.options())) is AssistiveTeacher
    with pytest.raises(ConfigError, match="teacher.feedback"):
        load_config({"teacher": {"name": "assistive", "feedback": "exams"}})
    with pytest.raises(ConfigError, match="teacher.rollouts"):
        load_config({"teacher": {"name": "assistive", "feedback": "rollouts", "rollouts": 0}})
    with pytest.raises(ConfigError, match="teacher.feedback"):
        load_config({"teacher": {"name": "assistive", "feedback": "rollouts"}, "reward": {"name": "mlp"}})
    with pytest.raises(ValueError, match="teacher.forget"):
        make_teacher("assistive", ctx, feedback="rollouts", forget=1.0)
    assert math.isclose(make_teacher("assistive", ctx, feedback="rollouts").eta0, 0.5)


def test_score_pool_with_one_eta_per_run_equals_each_run_scored_with_its_float():
    from torch_aitl.teachers import score_pool

    gen = torch.Generator().manual_seed(3)
    R, K, M, d = 4, 3, 2, 5
    mu_pi, pool = torch.randn(R, K, d, generator=gen), torch.randn(R, K, M, d, generator=gen)
    gap, eta = torch.randn(R, d, generator=gen), torch.tensor([0.1, 0.5, 1.0, 2.5])
    got = score_pool(mu_pi, pool, gap, eta)
    for r in range(R):
        torch.testing.assert_close(got[r], score_pool(mu_pi[r:r + 1], pool[r:r + 1], gap[r:r + 1], float(eta[r]))[0])


def test_on_a_world_with_cycles_the_estimates_warm_start_travels_in_the_state(tmp_path):
    """With cycles each fit's soft VI starts from the last solve's values, and each run's fit step
    may have been halved: both are the teacher's state, so a teacher loaded from its state dict
    continues bit for bit."""
    from test_teachers import _grid_file

    cfg = {**_cfg(), "env": {"name": "npz", "path": str(_grid_file(tmp_path))}}
    full = build_experiment(cfg)
    rows = [full.step() for _ in range(5)]
    first = build_experiment(cfg)
    for _ in range(2):
        first.step()
    assert {"warm_lam", "warm_V", "fit_scale"} <= set(first.teacher.state_dict())
    assert bool((first.teacher.fit_scale < 1).all())  # halved already: a resume must carry it
    resumed = _resumed(first, cfg, tmp_path)
    for t in range(2, 5):
        row = resumed.step()
        for k in ("task", "lambda_dist", "eta_hat", "lambda_hat_dist", "objective"):
            assert torch.equal(row[k], rows[t][k]), (t, k)


def test_on_a_world_with_cycles_the_default_step_is_kept_stable_by_the_likelihood(tmp_path, monkeypatch):
    """At the default fit_lr (0.5) a 4 x 4 gridworld's discounted counts make the fixed step too long
    for the likelihood's curvature: unguarded, the ascent oscillates and rounding-level differences
    (warm- against cold-started solves) grew to 10% of lambda_hat_dist. Each fit step that lowers
    the likelihood is taken back and the run's step halved (kept in the state), so the two agree to
    the solver's tolerance, and the estimate ends closer to what the teacher saw."""
    from test_teachers import _grid_file

    import torch_aitl.learners as learners

    cfg = {**_cfg(), "steps": 60, "env": {"name": "npz", "path": str(_grid_file(tmp_path))}}
    warm = build_experiment(cfg)
    rows = [warm.step() for _ in range(60)]
    scale = warm.teacher.state_dict()["fit_scale"]
    assert scale.shape == (3,) and bool((scale < 1).all()), scale  # the default step was too long here
    monkeypatch.setattr(learners.LinearWarmStart, "guess", lambda self, lam: None)  # every solve from scratch
    cold = build_experiment(cfg)
    for row in rows:
        cold_row = cold.step()
        assert torch.equal(cold_row["task"], row["task"])
        torch.testing.assert_close(cold_row["lambda_hat_dist"], row["lambda_hat_dist"], rtol=1e-8, atol=0)


def test_a_stale_kept_factorisation_cannot_cycle_the_estimates_solve(tmp_path):
    """A 6 x 6 gridworld at gamma 0.99: the teacher's estimate jumps between steps, and a chord step
    with the factorisation kept from an earlier estimate raised the residual, the Newton step that
    followed undid it, and so round (period 3) until the solver gave up at step 25 of the run. A
    chord step that raises a run's residual is now taken back for an exact Newton step, and the
    kept-factorisation solve ends where a solve from scratch does."""
    import numpy as np

    from torch_aitl.envs.gridworld import make_gridworld
    from torch_aitl.mdp_io import save_mdp
    from torch_aitl.planning import soft_value_iteration

    w = make_gridworld(6, gamma=0.99, seed=0)
    path = tmp_path / "g6.npz"
    save_mdp(path, w.mdp)
    with np.load(path) as f:
        arrays = dict(f)
    np.savez(path, **arrays, true_weights=np.linspace(-1, 1, w.mdp.num_features))
    exp = build_experiment({"env": {"name": "npz", "path": str(path)}, "runs": 4, "steps": 30,
                            "teacher": {"name": "assistive", "feedback": "rollouts"}})
    exp.run()
    assert exp.t == 30
    lam = exp.teacher.lam_hat
    kept = exp.teacher._solve(lam)  # the kept factorisations' solve at the final estimate
    cold = soft_value_iteration(exp.world.mdp, lam @ exp.world.mdp.features_masked.T, tol=1e-12)
    torch.testing.assert_close(kept.V, cold.V, rtol=0, atol=1e-9 * float(cold.V.abs().max()))
