"""Teachers: objective (6) batched == per-candidate loop, argmin, synthetic step, streams."""

import pytest
import torch

from torch_aitl.experiment import build_experiment
from torch_aitl.teachers import RunStreams, score_pool, synthetic_fit


def test_score_pool_equals_per_candidate_loop():
    gen = torch.Generator().manual_seed(0)
    R, K, M, d = 3, 4, 5, 6
    mu_pi = torch.randn(R, K, d, generator=gen)
    pool = torch.randn(R, K, M, d, generator=gen)
    gap = torch.randn(R, d, generator=gen)
    eta = 0.37
    got = score_pool(mu_pi, pool, gap, eta)
    ref = torch.empty(R, K, M)
    for r in range(R):
        for k in range(K):
            for m in range(M):
                g = mu_pi[r, k] - pool[r, k, m]
                # (6) is ||lambda_t - eta g - lambda*||^2 - ||lambda_t - lambda*||^2:
                ref[r, k, m] = (gap[r] - eta * g).norm() ** 2 - gap[r].norm() ** 2
    torch.testing.assert_close(got, ref)


def test_synthetic_fit_recovers_beta_and_zero_delta():
    gen = torch.Generator().manual_seed(1)
    gap = torch.randn(4, 5, generator=gen)
    beta = torch.tensor([0.0, 0.3, 1.0, 1.9])
    grad = beta[:, None] * gap
    b, delta = synthetic_fit(grad, gap, eta=0.5)  # beta in [0, 2]
    torch.testing.assert_close(b, beta)
    torch.testing.assert_close(delta, torch.zeros(4), atol=1e-12, rtol=0)
    b2, _ = synthetic_fit(-grad, gap, eta=0.5)  # pointing away: clipped to 0
    assert (b2 == 0).all()


def _exp(name, **kw):
    cfg = {"steps": kw.pop("steps", 5), "runs": kw.pop("runs", 3), "seed": 0, "teacher": {"name": name, **kw.pop("teacher", {})},
           "learner": {"eta": 0.5, "init": {"method": "gradient", "iters": 20}}, **kw}
    return build_experiment(cfg)


def test_assistive_teacher_returns_the_argmin_of_objective_6():
    exp = _exp("assistive", teacher={"demos_per_start": 3, "include_expected": True})
    teacher, learner = exp.teacher, exp.learner
    choice = teacher.choose(learner, 1)
    K = exp.world.start_states
    gap = learner.params - exp.target.lam_star
    eta = learner.eta_t()
    for r in range(exp.runs):  # brute force over the pool of run r
        best, best_val = None, float("inf")
        for k in range(len(K)):
            for m in range(teacher.mu_pool.shape[2]):
                g = learner.stats.mu[r, K[k]] - teacher.mu_pool[r, k, m]
                val = float(eta**2 * g @ g - 2 * eta * gap[r] @ g)
                if val < best_val:
                    best, best_val = (k, m), val
        assert int(choice.starts[r]) == int(K[best[0]])
        torch.testing.assert_close(choice.mu_xi[r], teacher.mu_pool[r, best[0], best[1]])
        assert float(choice.extras["objective"][r]) == pytest.approx(best_val)


def test_pool_contains_expected_feature_expectations_and_sampled_demos():
    exp = _exp("assistive", teacher={"demos_per_start": 4, "include_expected": True})
    pool = exp.teacher.mu_pool
    assert pool.shape == (3, 8, 5, 10)
    torch.testing.assert_close(pool[:, :, -1], exp.target.mu_expert[exp.world.start_states].expand(3, -1, -1))
    # Sampled demos are trajectories: the cell-type counts sum to sum_{tau<10} gamma^tau.
    disc = sum(0.99**t for t in range(10))
    torch.testing.assert_close(pool[:, :, :4, :6].sum(-1), torch.full((3, 8, 4), disc))
    with pytest.raises(ValueError, match="demos_per_start"):
        _exp("assistive", teacher={"demos_per_start": 0, "include_expected": False})


def test_synthetic_teacher_with_beta_one_over_eta_lands_on_lambda_star():
    exp = _exp("synthetic", steps=2)
    assert exp.teacher.beta is None
    exp.step()
    torch.testing.assert_close(exp.learner.params, exp.target.lam_star.expand(3, -1), atol=1e-10, rtol=0)


def test_synthetic_teacher_with_smaller_beta_contracts_geometrically():
    exp = _exp("synthetic", steps=3, teacher={"beta": 1.0})  # eta * beta = 0.5
    d0 = (exp.learner.params - exp.target.lam_star).norm(dim=-1)
    exp.step()
    d1 = (exp.learner.params - exp.target.lam_star).norm(dim=-1)
    torch.testing.assert_close(d1, 0.5 * d0)


def test_agnostic_starts_follow_p0_and_demos_are_expert_trajectories():
    exp = _exp("agnostic", runs=40, steps=3)
    c = exp.teacher.choose(exp.learner, 1)
    assert set(c.starts.tolist()) <= set(exp.world.start_states.tolist())
    assert len(set(c.starts.tolist())) >= 6  # 40 draws from 8 equally likely starts
    # The demonstration is a real trajectory: cell-type counts sum to the discounted length.
    torch.testing.assert_close(c.mu_xi[:, :6].sum(-1), torch.full((40,), sum(0.99**t for t in range(10))))


def test_blackbox_picks_start_with_largest_value_shortfall():
    exp = _exp("blackbox")
    c = exp.teacher.choose(exp.learner, 1)
    K = exp.world.start_states
    gap = exp.target.expert_value[K] - exp.learner.stats.value[:, K]
    assert torch.equal(c.starts, K[gap.argmax(-1)])


def test_run_streams_do_not_depend_on_the_batch():
    a = RunStreams(7, [0, 1, 2]).uniform(4, 2)
    b = RunStreams(7, [2]).uniform(4, 2)
    torch.testing.assert_close(a[2], b[0])
    assert not torch.allclose(a[0], a[1])
    assert not torch.allclose(RunStreams(8, [2]).uniform(4, 2), b)


def test_unknown_teacher_is_an_error():
    with pytest.raises(ValueError, match="teacher.name"):
        _exp("oracle")


# ---------------------------------------------------------------- expert pools in bounded memory


def _grid_file(tmp_path, n=4):
    """A small gridworld with cycles and no terminal state, as an npz world (horizon 20)."""
    import numpy as np

    from torch_aitl.envs.gridworld import make_gridworld
    from torch_aitl.mdp_io import save_mdp

    world = make_gridworld(n, gamma=0.9, seed=0)
    path = tmp_path / "grid.npz"
    save_mdp(path, world.mdp)
    arrays = dict(np.load(path))
    np.savez(path, **arrays, true_weights=np.linspace(-1, 1, world.mdp.num_features), horizon=np.array(20))
    return path


@pytest.mark.parametrize("teacher", ["assistive", "curriculum"])
def test_a_pool_drawn_in_chunks_is_the_pool_drawn_at_once(tmp_path, monkeypatch, teacher):
    """The pool is drawn a chunk of rows at a time (here one row of every run per chunk), summing the
    counts while sampling: the same numbers as drawing every run's uniforms at once and counting
    the stored trajectories, and the run streams end where one draw leaves them. Every chunk draws
    at most POOL_CHUNK_BYTES of uniforms (16 R H bytes per row of every run)."""
    import torch_aitl.teachers as teachers
    from torch_aitl.demonstrations import demo_occupancies, discounted_feature_counts, sample_trajectories

    cfg = {"env": {"name": "npz", "path": str(_grid_file(tmp_path))}, "runs": 3, "steps": 4, "seed": 3,
           "teacher": {"name": teacher, "demos_per_start": 2}}
    drawn = []
    draw = teachers.RunStreams.uniform

    def recorded(self, *shape):
        out = draw(self, *shape)
        drawn.append(out.numel() * out.element_size())
        return out

    exp = build_experiment(cfg)
    ctx, R, H = exp.teacher.ctx, exp.runs, exp.world.horizon
    monkeypatch.setattr(teachers, "POOL_CHUNK_BYTES", 16 * R * H)  # one row of every run per chunk
    monkeypatch.setattr(teachers.RunStreams, "uniform", recorded)
    streams = RunStreams(3, exp.run_ids)
    ctx.streams, ctx.occupancy = streams, demo_occupancies
    pool, mu, rho = exp.teacher._expert_pool(2, trajectories=True)
    K = ctx.start_states
    P = len(K) * 2
    assert len(drawn) == P and max(drawn) <= teachers.POOL_CHUNK_BYTES

    ref_streams = RunStreams(3, exp.run_ids)
    u = draw(ref_streams, P, H, 2)  # (R, P, H, 2) at once
    demos = sample_trajectories(ctx.mdp, ctx.target.expert_policy, K.repeat_interleave(2).repeat(R), horizon=H,
                                uniforms=u.reshape(-1, H, 2))
    assert torch.equal(mu, discounted_feature_counts(ctx.mdp, demos).reshape(R, len(K), 2, -1))
    assert torch.equal(rho, demo_occupancies(ctx.mdp, demos).reshape(R, len(K), 2, -1))
    sa, lengths = pool
    A = ctx.mdp.num_actions
    code = demos.states[:, :-1].clamp_min(0) * A + demos.actions.clamp_min(0)
    assert sa.dtype == torch.int32 and torch.equal(sa.long(), code.reshape(R, P, H))
    assert torch.equal(lengths, demos.lengths.reshape(R, P))
    assert (lengths == H).all()  # no terminal state: every rollout runs the horizon
    for a, b in zip(streams.state_dict(), ref_streams.state_dict()):
        assert torch.equal(a, b)
