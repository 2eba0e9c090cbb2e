"""The neural MCE-IRL learner and teacher: gradient checks, pool scoring, linear reduction, wiring.

The gradient checks mirror tests/test_gradient_check.py for a reward network: the learner's
closed-form direction ``J^T (rho^{pi, s0} - rho^xi)`` is minus the autograd gradient of the
causal log-likelihood through soft value iteration, in float64, both gradient modes.
"""

import os

import pytest
import torch

from torch_aitl import (
    TabularMDP,
    causal_log_likelihood,
    discounted_feature_counts,
    expected_causal_log_likelihood,
    occupancy_from,
    sample_trajectories,
    soft_value_iteration,
)
from torch_aitl.config import ConfigError, validate
from torch_aitl.envs import CELL_TYPES, FEATURE_NAMES, make_car_world
from torch_aitl.envs.variants import make_nonlinear_car_world
from torch_aitl.demonstrations import demo_occupancies
from torch_aitl.envs import make_world
from torch_aitl.evaluation import start_occupancies
from torch_aitl.experiment import build_experiment
from torch_aitl.learners import NeuralMCEIRL, SequentialMCEIRL, batch_fit, batch_mce_irl_lbfgs
from torch_aitl.rewards import FunctionalReward, LinearReward, make_reward_model
from torch_aitl.targets import make_target, shaping_free_projector
from torch_aitl.teachers import (
    AssistiveTeacher,
    NeuralAssistiveTeacher,
    RunStreams,
    TeachingContext,
    score_pool,
    score_pool_neural,
)

CONF = os.path.join(os.path.dirname(__file__), "..", "conf")
GRADS = ["implicit", "unroll"]
SMALL_MLP = {"_target_": "torch_aitl.rewards.MLPReward", "hidden": [8], "activation": "tanh"}
MLP_CFG = {"name": "mlp", "model": {**SMALL_MLP, "hidden": [16], "zero_output": True}, "eta": 0.05, "optimizer": "sgd",
           "fit": {"optimizer": "lbfgs", "lr": 1.0, "iters": 100}}


def _mlp(mdp, seed=0, spec=SMALL_MLP):
    return FunctionalReward(make_reward_model(spec, mdp.num_features, seed=seed), mdp)


def _theta(fn, R, seed=1, scale=0.5):
    return fn.theta0 + scale * torch.randn(R, fn.num_params, generator=torch.Generator().manual_seed(seed))


def stochastic_mdp(S=7, A=3, d=4, gamma=0.9, seed=0):
    g = torch.Generator().manual_seed(seed)
    T = torch.rand(S, A, S, generator=g) ** 2
    T = T / T.sum(-1, keepdim=True)
    T[-1] = 0.0
    T[-1, :, -1] = 1.0
    term = torch.zeros(S, dtype=torch.bool)
    term[-1] = True
    return TabularMDP(T, torch.randn(S, d, generator=g), gamma, torch.ones(S) / S, term)


# ------------------------------------------------------------------------------ occupancies


def test_demo_occupancies_give_the_feature_counts_and_discounted_lengths():
    world = make_car_world(seed=1)
    mdp = world.mdp
    pol = torch.softmax(torch.randn(mdp.num_states, 3, generator=torch.Generator().manual_seed(0)), -1)
    demos = sample_trajectories(mdp, pol, world.start_states.repeat(2), horizon=world.horizon + 2,
                                generator=torch.Generator().manual_seed(1))
    rho = demo_occupancies(mdp, demos)
    torch.testing.assert_close(rho @ mdp.features_masked, discounted_feature_counts(mdp, demos))
    # Every trajectory spends exactly `rows` steps before the terminal state.
    torch.testing.assert_close(rho.sum(-1), torch.full((16,), (1 - mdp.gamma**world.rows) / (1 - mdp.gamma)))
    assert (rho[:, mdp.terminal] == 0).all()


# --------------------------------------------------------------------------- gradient checks


@pytest.mark.parametrize("grad", GRADS)
def test_car_world_mlp_update_direction_is_minus_the_loglik_gradient(grad):
    world = make_car_world(seed=3)
    mdp = world.mdp
    gen = torch.Generator().manual_seed(0)
    expert = soft_value_iteration(mdp, world.reward(10 * world.true_weights)).policy
    starts = world.start_states[[0, 4, 6, 7]]
    demos = sample_trajectories(mdp, expert, starts, horizon=world.horizon + 1, generator=gen)
    fn = _mlp(mdp)
    theta = _theta(fn, R=4)
    learner = NeuralMCEIRL(mdp, fn, theta, eta=0.1)
    closed = -learner.gradient(starts, None, rho_xi=demo_occupancies(mdp, demos))  # (R, P): run r learns from demo r

    th = theta.clone().requires_grad_()
    res = soft_value_iteration(mdp, fn(th), grad=grad)  # (R, S, A)
    L = torch.stack([causal_log_likelihood(res.log_policy[r], demos[r], mdp.gamma)[0] for r in range(4)])
    (auto,) = torch.autograd.grad(L.sum(), th)
    assert closed.abs().max() > 1e-2
    torch.testing.assert_close(auto, closed, atol=1e-8, rtol=0)


@pytest.mark.parametrize("grad", GRADS)
def test_stochastic_mdp_expected_loglik_gradient_is_j_transpose_occupancy_gap(grad):
    mdp = stochastic_mdp()
    g = torch.Generator().manual_seed(6)
    expert = torch.softmax(2 * torch.randn(7, 3, generator=g), -1)
    fn = _mlp(mdp, spec={**SMALL_MLP, "hidden": [5, 4]})
    theta = _theta(fn, R=1, seed=2)
    learner = NeuralMCEIRL(mdp, fn, theta, eta=0.1)
    for s0 in (0, 3, 5):
        start = torch.nn.functional.one_hot(torch.tensor(s0), 7).double()
        th = theta[0].clone().requires_grad_()
        res = soft_value_iteration(mdp, fn(th), grad=grad)
        (auto,) = torch.autograd.grad(expected_causal_log_likelihood(mdp, res.log_policy, expert, start), th)
        rho_e = occupancy_from(mdp, expert, start)
        closed = -learner.gradient(torch.tensor([s0]), None, rho_xi=rho_e[None])[0]  # J^T (rho^E - rho^pi)
        torch.testing.assert_close(auto, closed, atol=1e-8, rtol=0)


# ----------------------------------------------------------------------------- pool scoring


def test_neural_objective_equals_a_per_candidate_autograd_loop():
    mdp = stochastic_mdp(S=9, seed=1)
    fn = _mlp(mdp)
    R, K, M, S = 2, 3, 2, mdp.num_states
    g = torch.Generator().manual_seed(3)
    theta, theta_star = _theta(fn, R, seed=4), _theta(fn, 1, seed=5)[0]
    rho_pi = torch.rand(R, K, S, generator=g)
    pool = torch.rand(R, K, M, S, generator=g)
    eta = 0.3
    gap = theta - theta_star
    obj, sq, inner = score_pool_neural(rho_pi, pool, fn.jvp(theta, gap), fn.gram(theta), eta)
    for r in range(R):
        for k in range(K):
            for m in range(M):
                th = theta[r].clone().requires_grad_()
                diff = rho_pi[r, k] - pool[r, k, m]
                (grad,) = torch.autograd.grad((fn.single(th) * diff).sum(), th)  # one gradient, the slow way
                after = (theta[r] - eta * grad - theta_star).norm() ** 2 - gap[r].norm() ** 2
                torch.testing.assert_close(obj[r, k, m], after)
                torch.testing.assert_close(sq[r, k, m], grad @ grad)
                torch.testing.assert_close(inner[r, k, m], gap[r] @ grad)


def test_linear_reward_reduces_the_neural_objective_to_objective_6():
    world = make_car_world(seed=0)
    mdp = world.mdp
    fn = FunctionalReward(LinearReward(10), mdp)
    g = torch.Generator().manual_seed(0)
    R, K, M = 3, 8, 4
    lam, lam_star = torch.randn(R, 10, generator=g), torch.randn(10, generator=g)
    pol = soft_value_iteration(mdp, fn(lam)).policy
    rho_pi = start_occupancies(mdp, pol, world.start_states)  # (R, K, S)
    demos = sample_trajectories(mdp, pol[0], world.start_states.repeat_interleave(M).repeat(R),
                                horizon=10, generator=g)
    rho_pool = demo_occupancies(mdp, demos).reshape(R, K, M, -1)
    phi = mdp.features_masked
    obj, _, _ = score_pool_neural(rho_pi, rho_pool, fn.jvp(lam, lam - lam_star), fn.gram(lam), 0.5)
    ref = score_pool(rho_pi @ phi, rho_pool @ phi, lam - lam_star, 0.5)
    torch.testing.assert_close(obj, ref, atol=1e-10, rtol=0)


def test_linear_module_learner_and_teacher_follow_the_linear_code_path():
    world = make_car_world(seed=0)
    mdp = world.mdp
    target = make_target(mdp, world.true_weights, radius=31.6)
    starts = world.start_states[:4]
    lam1 = batch_mce_irl_lbfgs(mdp, target.mu_expert[starts], starts).expand(3, -1).clone()
    lin = SequentialMCEIRL(mdp, lam1, eta=0.5, radius=31.6, eval_reward=target.true_reward)
    mod = NeuralMCEIRL(mdp, FunctionalReward(LinearReward(10), mdp), lam1, eta=0.5, radius=31.6,
                       eval_reward=target.true_reward)
    K = world.start_states

    def teacher(cls, occupancy):
        ctx = TeachingContext(mdp, target, K, world.horizon, 8, RunStreams(0, range(3)), occupancy=occupancy)
        return cls(ctx, demos_per_start=3, include_expected=True)

    t_lin, t_mod = teacher(AssistiveTeacher, None), teacher(NeuralAssistiveTeacher, demo_occupancies)
    torch.testing.assert_close(t_mod.rho_pool @ mdp.features_masked, t_lin.mu_pool)  # the same draws
    for t in range(1, 9):
        a, b = t_lin.choose(lin, t), t_mod.choose(mod, t)
        assert torch.equal(a.starts, b.starts)
        torch.testing.assert_close(a.mu_xi, b.mu_xi)
        for key in ("objective", "beta", "delta"):
            torch.testing.assert_close(a.extras[key], b.extras[key], atol=1e-8, rtol=1e-8)
        lin.step(a.starts, a.mu_xi)
        mod.step(b.starts, b.mu_xi, rho_xi=b.rho_xi)
        torch.testing.assert_close(mod.params, lin.params, atol=1e-10, rtol=0)
        torch.testing.assert_close(mod.stats.value, lin.stats.value, atol=1e-10, rtol=0)
    torch.testing.assert_close(mod.output_policy(True), lin.output_policy(True), atol=1e-10, rtol=0)


# ------------------------------------------------------------------------ learner and fits


def test_adam_step_is_torch_adam_on_the_closed_form_gradient():
    world = make_car_world(seed=0)
    mdp = world.mdp
    fn = _mlp(mdp)
    theta = _theta(fn, R=2)
    learner = NeuralMCEIRL(mdp, fn, theta, eta=0.01, optimizer="adam")
    ref = theta.clone().requires_grad_()
    opt = torch.optim.Adam([ref], lr=0.01)
    expert = soft_value_iteration(mdp, world.reward(10 * world.true_weights)).policy
    starts = world.start_states[[4, 7]]
    rho_e = occupancy_from(mdp, expert, torch.nn.functional.one_hot(starts, mdp.num_states).double())
    for _ in range(3):
        ref.grad = learner.gradient(starts, None, rho_xi=rho_e)
        opt.step()
        learner.step(starts, None, rho_xi=rho_e)
        torch.testing.assert_close(learner.params, ref.detach(), atol=1e-12, rtol=0)


def test_state_dict_round_trip_resumes_the_same_trajectory():
    mdp = make_car_world(seed=0).mdp
    fn = _mlp(mdp)
    rho = torch.rand(2, mdp.num_states, generator=torch.Generator().manual_seed(0)) * mdp.nonterminal
    starts = torch.tensor([0, 20])
    a = NeuralMCEIRL(mdp, fn, _theta(fn, 2), eta=0.01, optimizer="adam")
    a.step(starts, None, rho_xi=rho)
    b = NeuralMCEIRL(mdp, fn, fn.theta0.expand(2, -1), eta=0.01, optimizer="adam")
    b.load_state_dict(a.state_dict())
    a.step(starts, None, rho_xi=rho)
    b.step(starts, None, rho_xi=rho)
    assert torch.equal(a.params, b.params) and torch.equal(a.averaged_reward(), b.averaged_reward())


def test_batch_fit_recovers_a_soft_expert():
    mdp = stochastic_mdp(S=8, seed=2)
    fn = _mlp(mdp, spec={**SMALL_MLP, "hidden": [6]})
    true = _theta(fn, 1, seed=9, scale=1.0)[0]
    expert = soft_value_iteration(mdp, fn(true)).policy
    rho_e = occupancy_from(mdp, expert, mdp.initial)
    fitted = batch_fit(mdp, fn, fn.theta0, rho_e, mdp.initial, iters=300)
    pol = soft_value_iteration(mdp, fn(fitted)).policy
    torch.testing.assert_close(occupancy_from(mdp, pol, mdp.initial), rho_e, atol=1e-6, rtol=0)  # moments matched
    with pytest.raises(ValueError, match="reward.fit.optimizer"):
        batch_fit(mdp, fn, fn.theta0, rho_e, mdp.initial, optimizer="newton")


def test_shaping_free_projector_removes_exactly_the_policy_invariant_rewards():
    mdp = make_car_world(seed=0).mdp
    P = shaping_free_projector(mdp)
    torch.testing.assert_close(P @ P, P, atol=1e-12, rtol=0)
    g = torch.Generator().manual_seed(0)
    r = torch.randn(mdp.num_states, generator=g) * mdp.nonterminal
    pol = soft_value_iteration(mdp, r).policy
    invariant = r - P @ r  # changes no soft-optimal policy
    torch.testing.assert_close(soft_value_iteration(mdp, r + 5 * invariant).policy, pol, atol=1e-12, rtol=0)
    assert (soft_value_iteration(mdp, r + P @ torch.randn(mdp.num_states, generator=g)).policy - pol).abs().max() > 0.1
    # Car world: only the difference between the two cells of a row (rows 1..9) matters: 8 * 9 directions.
    assert int(torch.linalg.matrix_rank(P)) == 72


# --------------------------------------------------------------------------- the variant world


def test_variant_world_reward_is_what_the_config_says():
    env = {"name": "car_nonlinear", "layout_seed": 2, "weights": [1, -1, -0.5, -5, -10, 3, -2, -5, 0.5, 0],
           "interactions": [{"features": ["HOV", "car1"], "weight": -5.0}, {"features": ["grass", "ped1"], "weight": 2.0}]}
    world = make_world(env)
    assert world.true_weights is None  # the World protocol: the expert's reward is not linear in phi
    z = sum(abs(w) for w in env["weights"]) + 7.0
    assert world.normalizer == pytest.approx(z)
    w = dict(zip(FEATURE_NAMES, env["weights"]))
    L, rows, _ = world.layout.shape
    for lane in range(L):  # from the layout, the slow way
        for row in range(rows):
            for col in range(2):
                kind = CELL_TYPES[world.layout[lane, row, col]]
                ahead = CELL_TYPES[world.layout[lane, row + 1, col]] if row + 1 < rows else None
                car1, ped1 = float(ahead == "car"), float(ahead == "ped")
                r = w[kind] + w["car1"] * car1 + w["ped1"] * ped1 + w["nocar1"] * (1 - car1) + w["noped1"] * (1 - ped1)
                r += -5.0 * (kind == "HOV") * car1 + 2.0 * (kind == "grass") * ped1
                s = world.state_index(lane, row, col)
                assert float(world.true_reward()[s]) == pytest.approx(r / z, abs=1e-14), (lane, row, col)
    assert float(world.true_reward()[world.terminal_state]) == 0.0
    # Not linear in phi: the best least-squares linear fit leaves a residual.
    phi = world.mdp.features_masked
    lam = torch.linalg.lstsq(phi, world.true_reward()[:, None]).solution
    assert (phi @ lam[:, 0] - world.true_reward()).abs().max() > 1e-2


def test_default_variant_is_the_carpool_lane_and_without_interactions_it_is_linear():
    world = make_nonlinear_car_world()
    assert world.lane_names[7].startswith("T7 HOV lane with carpools")
    assert (world.layout[:7] == make_car_world(seed=0).layout[:7]).all()  # T0-T6 as the paper's world
    hov_behind_car = (world.mdp.features[:, 5] == 1) & (world.mdp.features[:, 6] == 1)
    assert hov_behind_car.any()
    torch.testing.assert_close(world.true_reward()[hov_behind_car], torch.full((int(hov_behind_car.sum()),), -4.0 / 32.5))
    lin = make_nonlinear_car_world(interactions=[])
    torch.testing.assert_close(lin.true_reward(), lin.true_weights @ lin.mdp.features_masked.T)
    torch.testing.assert_close(lin.reward(), lin.true_reward())  # reward() is the true reward in every car world
    with pytest.raises(ValueError, match="env.interactions\\[0\\].features"):
        make_nonlinear_car_world(interactions=[{"features": ["HOV", "bus"], "weight": 1.0}])


# ------------------------------------------------------------------------ experiment wiring


def _neural_cfg(teacher, steps=6, runs=2, **kw):
    return {"steps": steps, "runs": runs, "seed": 0, "env": {"name": "car_nonlinear"}, "reward": MLP_CFG,
            "teacher": {"name": teacher, **kw}, "learner": {"schedule": "constant"}}


def test_neural_experiment_is_batched_like_the_linear_one_and_assistive_beats_agnostic():
    cfg = _neural_cfg("assistive", steps=15, runs=3, include_expected=True)
    batched = build_experiment(cfg).run().stacked()
    single = build_experiment(cfg, run_ids=[2]).run().stacked()
    assert torch.equal(single["task"][:, 0], batched["task"][:, 2])
    for k in ("lambda_dist", "reward_dist", "reward_dist_id", "value_gap"):
        torch.testing.assert_close(single[k][:, 0], batched[k][:, 2], atol=1e-9, rtol=0)
    agn = build_experiment(_neural_cfg("agnostic", steps=15, runs=3)).run().stacked()
    torch.testing.assert_close(agn["reward_dist_id"][0], batched["reward_dist_id"][0])
    assert batched["reward_dist_id"][-1].mean() < 0.8 * agn["reward_dist_id"][-1].mean()
    assert batched["lambda_dist"][-1].mean() < agn["lambda_dist"][-1].mean()


def test_linear_learner_on_the_variant_gets_the_best_linear_target():
    exp = build_experiment({"steps": 2, "runs": 1, "env": {"name": "car_nonlinear"}, "teacher": {"name": "agnostic"}})
    assert isinstance(exp.learner, SequentialMCEIRL)
    world = exp.world
    torch.testing.assert_close(exp.target.true_reward, world.true_reward())
    starts = world.start_states
    # lambda* is an MCE-IRL optimum: its feature expectations match the expert's over P0 ...
    torch.testing.assert_close(world.mdp.initial[starts] @ exp.target.mu_star[starts],
                               world.mdp.initial[starts] @ exp.target.mu_expert[starts], atol=1e-6, rtol=0)
    exp.run()
    assert "reward_dist" not in exp.metrics()


def test_hydra_composes_reward_mlp_teacher_assistive_and_a_short_run_logs_to_tensorboard(tmp_path):
    from hydra import compose, initialize_config_dir
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torch_aitl.app.records import read_metrics
    from torch_aitl.app.runner import run

    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["reward=mlp", "teacher=assistive", "env=car_nonlinear", "steps=3", "runs=2",
                                           "reward.model.hidden=[8]", "logging.progress=false", "logging.figures=false"])
        default = compose("config")
    assert default.reward.name == "linear"
    assert cfg.reward.model._target_ == "torch_aitl.rewards.MLPReward" and cfg.teacher.name == "assistive"
    validate(cfg)
    summary = run(cfg, str(tmp_path))
    assert summary["teacher"] == "assistive" and summary["steps"] == 3
    table = read_metrics(str(tmp_path / "metrics.csv"))["assistive"]
    assert table["reward_dist_id"].shape == (4, 2)
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert {"metrics/reward_dist", "metrics/reward_dist_id", "metrics/value_gap"} <= set(tags)
    assert len(acc.Scalars("metrics/reward_dist_id")) == 4


@pytest.mark.parametrize(
    "overrides, match",
    [(["reward=mlp", "teacher=synthetic"], "teacher.name"), (["reward=mlp", "reward.optimizer=lbfgs"], "reward.optimizer"),
     (["reward=mlp", "reward.eta=0"], "reward.eta"), (["reward=mlp", "~reward.model._target_"], "reward.model._target_"),
     (["env=car_nonlinear", "env.interactions=[{features: [HOV], weight: 1}]"], "env.interactions"),
     (["env.name=moon"], "env.name"), (["reward=custom"], "reward.model._target_"),
     (["reward=mlp", "expert.kind=optimal"], "expert.kind")],
)
def test_bad_neural_configs_are_rejected_with_the_key(overrides, match):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    with pytest.raises(ConfigError, match=match):
        validate(cfg)


def test_the_synthetic_teacher_refuses_a_neural_learner():
    with pytest.raises(ValueError, match="synthetic"):
        build_experiment({"reward": MLP_CFG, "teacher": {"name": "synthetic"}, "steps": 1, "runs": 1})


def test_a_neural_run_resumed_from_its_state_continues_identically():
    cfg = _neural_cfg("agnostic", steps=5, runs=2)
    full = build_experiment(cfg).run().stacked()
    first = build_experiment(cfg)
    for _ in range(2):
        first.step()
    second = build_experiment(cfg)
    second.learner.load_state_dict(first.learner.state_dict())
    second.teacher.load_state_dict(first.teacher.state_dict())
    second.t = first.t
    rest = second.run().stacked()
    for k in ("lambda_dist", "reward_dist_id", "value_gap"):
        torch.testing.assert_close(rest[k], full[k][3:], atol=1e-12, rtol=0)  # steps 3..5


def test_a_users_own_module_plugs_in_through_hydra_without_library_changes():
    from hydra import compose, initialize_config_dir

    own = "test_rewards.QuadraticReward"  # tests/test_rewards.py, outside the package
    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["reward=custom", f"reward.model._target_={own}", "+reward.model.scale=2.0",
                                           "teacher=assistive", "steps=2", "runs=1"])
    validate(cfg)
    exp = build_experiment(cfg)
    assert type(exp.learner.reward_fn.module).__name__ == "QuadraticReward" and exp.learner.params.shape == (1, 20)
    h = exp.run().stacked()
    assert torch.isfinite(h["reward_dist_id"]).all()
