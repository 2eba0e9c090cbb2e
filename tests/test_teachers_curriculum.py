"""The curriculum teacher: its scores and picks against a slow loop, batched == one at a time, any world."""

import math

import pytest
import torch

from torch_aitl import Experiment, Probes, RunStreams, SequentialMCEIRL, TeachingContext, make_target, make_teacher
from torch_aitl.config import ConfigError, load_config
from torch_aitl.demonstrations import discounted_feature_counts, sample_trajectories
from torch_aitl.experiment import build_experiment
from torch_aitl.teachers import CurriculumTeacher

from test_experiment import _TinyWorld


def _exp(runs=2, steps=4, **teacher):
    cfg = {"steps": steps, "runs": runs, "seed": 4, "teacher": {"name": "curriculum", "demos_per_start": 2, **teacher},
           "learner": {"eta": 0.5, "init": {"method": "gradient", "iters": 20}}}
    return build_experiment(cfg)


def _reference_pool(exp, M):
    """The pool drawn the slow way: run by run, candidate by candidate, from a fresh copy of each run's stream."""
    ctx = exp.teacher.ctx
    K, H = ctx.start_states, ctx.horizon
    pool = []
    for r in exp.run_ids:
        u = RunStreams(ctx.streams.seed, [r]).uniform(len(K) * M, H, 2)[0]
        rows = []
        for j, s in enumerate(K.repeat_interleave(M).tolist()):
            demo = sample_trajectories(ctx.mdp, ctx.target.expert_policy, torch.tensor([s]), horizon=H,
                                       uniforms=u[j:j + 1])
            L = int(demo.lengths[0])
            rows.append((s, demo.states[0, :L].tolist(), demo.actions[0, :L].tolist(),
                         discounted_feature_counts(ctx.mdp, demo)[0]))
        pool.append(rows)
    return pool


def _log_lik(policy, states, actions):
    return sum(math.log(float(policy[s, a])) for s, a in zip(states, actions))


@pytest.mark.parametrize("variant", ["cur", "learner"])
def test_picks_the_argmax_of_the_difficulty_computed_the_slow_way(variant):
    M = 2
    exp = _exp(variant=variant, aggregate="demo")
    exp.step()  # a learner that has moved once
    choice = exp.teacher.choose(exp.learner, exp.t + 1)
    expert = exp.target.expert_policy
    for r, rows in enumerate(_reference_pool(exp, M)):
        pi = exp.learner.stats.policy[r]
        scores = []
        for s, states, actions, _ in rows:
            learner_ll = _log_lik(pi, states, actions)
            scores.append(_log_lik(expert, states, actions) - learner_ll if variant == "cur" else -learner_ll)
        best = max(range(len(scores)), key=lambda j: scores[j])
        assert int(choice.starts[r]) == rows[best][0]
        torch.testing.assert_close(choice.mu_xi[r], rows[best][3])
        assert float(choice.extras["difficulty"][r]) == pytest.approx(scores[best], rel=1e-10, abs=1e-10)


def test_aggregate_start_ranks_start_states_by_the_sum_of_ratios_and_teaches_the_exact_expectation():
    M = 2
    exp = _exp(aggregate="start")
    choice = exp.teacher.choose(exp.learner, 1)
    expert = exp.target.expert_policy
    K = exp.teacher.ctx.start_states.tolist()
    for r, rows in enumerate(_reference_pool(exp, M)):
        pi = exp.learner.stats.policy[r]
        total = {s: 0.0 for s in K}  # sum over the start's rollouts of P(xi | pi^E) / P(xi | pi_t)
        for s, states, actions, _ in rows:
            total[s] += math.exp(_log_lik(expert, states, actions) - _log_lik(pi, states, actions))
        best = max(K, key=lambda s: total[s])
        assert int(choice.starts[r]) == best
        torch.testing.assert_close(choice.mu_xi[r], exp.target.mu_expert[best])
        assert float(choice.extras["difficulty"][r]) == pytest.approx(math.log(total[best]), rel=1e-10)


def test_cur_l_by_start_sums_the_rollouts_minus_log_likelihoods_as_the_authors():
    """Cur-L with aggregate=start: sum over the start's rollouts of -log P(xi | pi_t) (not log sum 1 / P)."""
    M = 2
    exp = _exp(variant="learner", aggregate="start")
    exp.step()
    choice = exp.teacher.choose(exp.learner, exp.t + 1)
    K = exp.teacher.ctx.start_states.tolist()
    for r, rows in enumerate(_reference_pool(exp, M)):
        pi = exp.learner.stats.policy[r]
        total = {s: 0.0 for s in K}
        for s, states, actions, _ in rows:
            total[s] -= _log_lik(pi, states, actions)
        best = max(K, key=lambda s: total[s])
        assert int(choice.starts[r]) == best
        assert float(choice.extras["difficulty"][r]) == pytest.approx(total[best], rel=1e-10)


def test_hard_optimal_expert_in_the_ratio():
    """expert=optimal: log pi^E is the hard-optimal policy of the true reward (value iteration written here)."""
    import numpy as np

    M = 2
    exp = _exp(aggregate="demo", expert="optimal")
    choice = exp.teacher.choose(exp.learner, 1)
    mdp = exp.teacher.ctx.mdp
    T = mdp.dense_transitions().numpy()
    r = exp.target.true_reward.numpy() * mdp.nonterminal.numpy()
    V = np.zeros(mdp.num_states)
    for _ in range(mdp.depth + 1):  # bounded depth: exact after depth backups
        V = np.where(mdp.terminal.numpy(), 0.0, (r[:, None] + mdp.gamma * T @ V).max(1))
    Q = r[:, None] + mdp.gamma * T @ V
    best_set = Q >= Q.max(1, keepdims=True) - 1e-9 * np.maximum(1, np.abs(Q).max(1, keepdims=True))
    hard = best_set / best_set.sum(1, keepdims=True)
    tiny = torch.finfo(torch.float64).tiny
    for run, rows in enumerate(_reference_pool(exp, M)):
        pi = exp.learner.stats.policy[run]
        scores = [sum(math.log(max(hard[s, a], tiny)) for s, a in zip(st, ac)) - _log_lik(pi, st, ac)
                  for _, st, ac, _ in rows]
        j = max(range(len(scores)), key=lambda k: scores[k])
        assert int(choice.starts[run]) == rows[j][0]
        assert float(choice.extras["difficulty"][run]) == pytest.approx(scores[j], rel=1e-10)
    with pytest.raises(ConfigError, match="teacher.expert"):
        load_config({"teacher": {"name": "curriculum", "expert": "soft"}})


def test_a_learner_that_is_the_expert_finds_every_demonstration_equally_hard_under_cur_only():
    exp = _exp()
    teacher = exp.teacher
    expert = exp.target.expert_policy.expand(exp.runs, -1, -1)
    torch.testing.assert_close(teacher.scores(expert), torch.zeros(exp.runs, 8, 2, dtype=expert.dtype),
                               atol=1e-12, rtol=0)
    learner_only = CurriculumTeacher(teacher.ctx, variant="learner", aggregate="demo", demos_per_start=2)
    assert bool((learner_only.scores(expert) > 0).any())  # the expert's own -log-likelihood


@pytest.mark.parametrize("teacher", [{}, {"variant": "learner", "aggregate": "demo"}])
def test_batched_runs_equal_one_at_a_time_runs(teacher):
    cfg = {"steps": 5, "runs": 3, "seed": 2, "teacher": {"name": "curriculum", **teacher},
           "learner": {"init": {"method": "gradient", "iters": 20}}}
    batched = build_experiment(cfg).run().stacked()
    single = build_experiment(cfg, run_ids=[2]).run().stacked()
    assert torch.equal(single["task"][:, 0], batched["task"][:, 2])
    torch.testing.assert_close(single["lambda_dist"][:, 0], batched["lambda_dist"][:, 2])


def test_any_world_with_the_protocol_and_a_neural_learner():
    world = _TinyWorld()
    mdp = world.mdp
    target = make_target(mdp, world.true_weights, scale=2.0)
    learner = SequentialMCEIRL(mdp, torch.zeros(2, 3), eta=0.3, eval_reward=target.true_reward)
    ctx = TeachingContext(mdp, target, torch.arange(6), world.horizon, 4, RunStreams(0, range(2)))
    exp = Experiment(world, target, learner, make_teacher("curriculum", ctx, demos_per_start=3), 4,
                     Probes((0, 1, 2), {}), [0, 1])
    hist = exp.run().stacked()
    assert hist["task"].shape == (5, 2) and bool((hist["task"][1:] >= 0).all())
    # A learner that needs occupancies gets the chosen rollout's occupancy, consistent with its features.
    neural = build_experiment({"steps": 2, "runs": 2, "teacher": {"name": "curriculum", "demos_per_start": 2},
                               "reward": {"name": "mlp", "fit": {"iters": 5}}})
    choice = neural.teacher.choose(neural.learner, 1)
    torch.testing.assert_close(choice.rho_xi @ neural.world.mdp.features_masked, choice.mu_xi)


def test_config_and_bad_options():
    c = load_config({"teacher": {"name": "curriculum"}})
    assert (c.teacher.variant, c.teacher.aggregate, c.teacher.demos_per_start) == ("cur", "start", 5)
    assert c.learner.schedule == "constant"
    with pytest.raises(ConfigError, match="teacher.variant"):
        load_config({"teacher": {"name": "curriculum", "variant": "teacher"}})
    with pytest.raises(ConfigError, match="teacher.demos_per_start"):
        load_config({"teacher": {"name": "curriculum", "demos_per_start": 0}})
    ctx = _exp().teacher.ctx
    with pytest.raises(ValueError, match="teacher.aggregate"):
        make_teacher("curriculum", ctx, aggregate="lane")
