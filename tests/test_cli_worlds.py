"""Any MDP from the command line: ``train.py env=npz|gym`` and ``aitl-fit``.

The world is a 3 x 3 grid with slip, written the slow obvious way: every move can be undone, so
the MDP has cycles and no terminal state (the car world is a DAG). Subprocesses where the
command line itself is what is tested; the experiment on generic worlds in-process.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_aitl.config import TEACHERS, ConfigError, load_config
from torch_aitl.demonstrations import discounted_feature_counts, sample_trajectories, save_demonstrations
from torch_aitl.envs.tabular import TabularWorld
from torch_aitl.evaluation import feature_expectations, policy_value
from torch_aitl.experiment import build_experiment
from torch_aitl.mdp_io import save_mdp
from torch_aitl.mdp import TabularMDP
from torch_aitl.planning import soft_value_iteration
from torch_aitl.targets import fisher_matrix, identifiable_projector

ROOT = Path(__file__).resolve().parents[1]
MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1), (0, 0))  # up, right, down, left, stay
GOAL, LAVA = 8, (3, 4)
W = [1.0, -1.0]  # goal, lava


def grid_mdp(slip: float = 0.1, gamma: float = 0.9) -> TabularMDP:
    """3 x 3 grid; an action moves as intended w.p. ``1 - slip``, else one of the other four moves."""
    n, A = 3, len(MOVES)
    T = np.zeros((n * n, A, n * n))
    for s in range(n * n):
        r, c = divmod(s, n)
        for a in range(A):
            for b, (dr, dc) in enumerate(MOVES):
                p = 1 - slip if a == b else slip / (A - 1)
                T[s, a, min(max(r + dr, 0), n - 1) * n + min(max(c + dc, 0), n - 1)] += p
    phi = np.zeros((n * n, 2))
    phi[GOAL, 0] = 1.0
    phi[list(LAVA), 1] = 1.0
    p0 = np.zeros(n * n)
    p0[[0, 2, 6]] = 1 / 3
    return TabularMDP(T, phi, gamma, p0, dtype=torch.float64)


def write_world(path: Path, *, weights: bool = True, **extras) -> Path:
    save_mdp(path, grid_mdp())
    with np.load(path) as f:
        arrays = dict(f)
    if weights:
        arrays["true_weights"] = np.array(W)
    np.savez(path, **arrays, feature_names=np.array(["goal", "lava"]), grid_shape=np.array([3, 3]), **extras)
    return path


def run(args: list[str], cwd: Path, module: str | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", module] if module else [sys.executable, str(ROOT / "train.py")]
    return subprocess.run(cmd + args, cwd=cwd, capture_output=True, text=True, timeout=600,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


QUIET = ["logging.progress=false", "logging.tensorboard=false"]


def read_rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------- train.py env=npz


def test_train_npz_with_the_files_weights_and_with_command_line_weights(tmp_path):
    m = write_world(tmp_path / "M.npz")
    res = run(["env=npz", f"env.path={m}", "teacher=assistive", "runs=2", "steps=5", f"hydra.run.dir={tmp_path / 'a'}",
               *QUIET], tmp_path)
    assert res.returncode == 0, res.stderr
    for f in ("metrics.csv", "summary.json", "convergence.png", "curriculum.png"):
        assert (tmp_path / "a" / f).exists(), f
    rows = read_rows(tmp_path / "a" / "metrics.csv")
    assert {"mu_dist_T0", "mu_dist_T1", "mu_dist_T2", "mu_gap_goal", "mu_gap_lava", "value_gap"} <= set(rows[0])
    # init_tasks defaults to none on these worlds: lambda_1 = 0, so step 0's distance is ||lambda*||,
    # lambda* the expert's lambda_true = 10 w projected onto the identifiable subspace.
    mdp = grid_mdp()
    lam_true = 10 * torch.tensor(W, dtype=torch.float64)
    lam_star = identifiable_projector(fisher_matrix(mdp, lam_true)) @ lam_true
    assert float(rows[0]["lambda_dist"]) == pytest.approx(float(lam_star.norm()), rel=1e-9)

    bare = write_world(tmp_path / "bare.npz", weights=False)
    res = run(["env=npz", f"env.path={bare}", "env.true_weights=[1.0,-1.0]", "teacher=assistive", "runs=2", "steps=5",
               f"hydra.run.dir={tmp_path / 'b'}", "logging.figures=false", *QUIET], tmp_path)
    assert res.returncode == 0, res.stderr
    assert read_rows(tmp_path / "b" / "metrics.csv") == rows  # the same expert, given the other way


def test_train_npz_bad_input_exits_2_with_one_line(tmp_path):
    bare = write_world(tmp_path / "bare.npz", weights=False)  # a file without the expert's reward
    res = run(["env=npz", f"env.path={bare}", f"hydra.run.dir={tmp_path / 'x'}", *QUIET], tmp_path)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: env.true_weights=None is invalid"), res.stderr
    assert not (tmp_path / "x" / "metrics.csv").exists()


@pytest.mark.parametrize("env, key", [
    ({"true_weights": [1.0]}, "env.true_weights"),  # d = 2 features
    ({}, "env.true_weights"),  # no expert reward in the file or the config
    ({"path": "nowhere.npz"}, "env.path"),
    ({"true_weights": W, "tasks": [[0], [99]]}, r"env.tasks\[1\]"),
    ({"true_weights": W, "horizon": 0}, "env.horizon"),
])
def test_npz_bad_values_are_named_before_any_computation(tmp_path, env, key):
    bare = str(write_world(tmp_path / "bare.npz", weights=False))
    with pytest.raises(ConfigError, match=f"^{key}="):
        load_config({"env": {"name": "npz", "path": bare, **env}})


def test_npz_and_gym_options_are_the_same_from_hydra_and_from_a_dict(tmp_path):
    from hydra import compose, initialize_config_dir

    m = str(write_world(tmp_path / "M.npz"))
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        hydra_npz = compose("config", overrides=["env=npz", f"env.path={m}"])
        hydra_gym = compose("config", overrides=["env=gym", "env.id=FrozenLake-v1"])
        overridden = compose("config", overrides=["env=npz", f"env.path={m}", "init_tasks=[1]", "learner.radius=50"])
    a = load_config(hydra_npz)
    assert a == load_config({"env": {"name": "npz", "path": m}})
    assert a.init_tasks == [] and a.learner.radius == 1000.0  # what the option implies
    c = load_config(overridden)
    assert c.init_tasks == [1] and c.learner.radius == 50.0  # the command line wins
    pytest.importorskip("gymnasium")
    assert load_config(hydra_gym) == load_config({"env": {"name": "gym", "id": "FrozenLake-v1"}})
    with pytest.raises(ConfigError, match=r"env.path='\?\?\?' is invalid"):
        load_config({"env": {"name": "npz"}})


def test_early_checks_read_the_file(tmp_path):
    m = write_world(tmp_path / "M.npz", tasks=np.array([[0, 2], [6, -1]]))
    env = load_config({"env": {"name": "npz", "path": str(m)}}).env
    assert env.num_tasks() == 2 and env.feature_names() == ("goal", "lava") and env.discount() == 0.9
    assert env.max_feature_norm() == 1.0 and env.max_reward(10.0) == 10.0
    with pytest.raises(ConfigError, match="init_tasks"):
        load_config({"env": {"name": "npz", "path": str(m)}, "init_tasks": [2]})
    with pytest.raises(ConfigError, match="expert.scale"):
        load_config({"env": {"name": "npz", "path": str(m)}, "expert": {"scale": 1e20}})


# ------------------------------------------------------------------------- train.py env=gym


def test_train_gym_frozen_lake(tmp_path):
    pytest.importorskip("gymnasium")
    res = run(["env=gym", "env.id=FrozenLake-v1", "env.gamma=0.9", "runs=2", "steps=5", "logging.figures=false",
               f"hydra.run.dir={tmp_path}", *QUIET], tmp_path)
    assert res.returncode == 0, res.stderr
    rows = read_rows(tmp_path / "metrics.csv")
    assert len(rows) == 2 * 6 and all(r["task"] in ("-1", "0") for r in rows)  # one task: the start cell


@pytest.mark.slow
def test_train_gym_cliff_walking(tmp_path):
    pytest.importorskip("gymnasium")
    res = run(["env=gym", "env.id=CliffWalking-v1", "teacher=agnostic", "runs=2", "steps=5",
               f"hydra.run.dir={tmp_path}", *QUIET], tmp_path)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "summary.json").exists()


def _toy_text_teaches(env_id: str, tmp_path: Path) -> tuple[float, float, float]:
    """The README's ``python train.py env=gym env.id=<id> runs=4 steps=100``, for the assistive and
    the agnostic teacher (one batched sweep): the mean ||lambda - lambda*|| at t = 0 and each
    teacher's at t = 100."""
    sweep = tmp_path / "sweep"
    res = run(["-m", "env=gym", f"env.id={env_id}", "runs=4", "steps=100", "teacher=assistive,agnostic",
               f"hydra.sweep.dir={sweep}", "logging.figures=false", *QUIET], tmp_path)
    assert res.returncode == 0, res.stderr
    final = [json.loads((sweep / str(j) / "summary.json").read_text()) for j in (0, 1)]
    assert [f["teacher"] for f in final] == ["assistive", "agnostic"]
    def mean_at(j: int, step: str) -> float:
        rows = [float(r["lambda_dist"]) for r in read_rows(sweep / str(j) / "metrics.csv") if r["step"] == step]
        return sum(rows) / len(rows)

    return mean_at(0, "0"), mean_at(0, "100"), mean_at(1, "100")


def test_the_readmes_frozen_lake_line_teaches_assistive_ahead_of_agnostic(tmp_path):
    """With the default step size (learner.eta=auto) the learner improves and the assistive teacher
    stays ahead; at the old fixed eta 0.5 it got worse (6.3 -> 18.1, docs/own-mdp-cli.md)."""
    pytest.importorskip("gymnasium")
    start, assistive, agnostic = _toy_text_teaches("FrozenLake-v1", tmp_path)
    assert assistive < agnostic < start


@pytest.mark.slow  # about 90 s on 2 cores (the README says ~100 s per teacher run alone)
def test_the_readmes_taxi_line_teaches_assistive_ahead_of_agnostic(tmp_path):
    pytest.importorskip("gymnasium")
    start, assistive, agnostic = _toy_text_teaches("Taxi-v4", tmp_path)
    assert assistive < agnostic < start


def test_gym_without_gymnasium_exits_2_with_the_install_line(tmp_path):
    # Run train.py with gymnasium made unimportable (as when the extra is not installed).
    code = ("import runpy, sys; sys.modules['gymnasium'] = None; "
            f"sys.argv = ['train.py', 'env=gym', 'env.id=FrozenLake-v1', 'hydra.run.dir={tmp_path}']; "
            f"runpy.run_path({str(ROOT / 'train.py')!r}, run_name='__main__')")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == ['error: env=gym needs gymnasium, which is not installed: '
                                               'pip install -e ".[gym]"']


# ------------------------------------------------------------------- the experiment, in-process


def state_action_world(path: Path) -> Path:
    """The grid with an expert paid on pairs: the linear reward plus a cost for standing still."""
    mdp = grid_mdp()
    r = (mdp.features_masked @ torch.tensor(W, dtype=torch.float64)).numpy()[:, None].repeat(5, 1)
    r[:, 4] -= 0.5
    return write_world(path, weights=False, true_reward=r)


@pytest.mark.parametrize("teacher", sorted(TEACHERS))
def test_every_teacher_on_a_state_action_expert_with_ragged_tasks(tmp_path, teacher):
    m = state_action_world(tmp_path / "M.npz")
    cfg = {"env": {"name": "npz", "path": str(m), "tasks": [[0, 2], [6]]}, "teacher": {"name": teacher},
           "runs": 2, "steps": 4}
    exp = build_experiment(cfg)
    world, tgt = exp.world, exp.target
    assert world.state_action and tgt.true_reward.shape == (9, 5)
    hist = exp.run().stacked()
    assert all(torch.isfinite(v).all() for k, v in hist.items() if k != "task")
    # The expert is soft-optimal for scale * r(s, a), planned on pairs.
    expert = soft_value_iteration(world.mdp, 10.0 * tgt.true_reward, state_action=True).policy
    assert torch.allclose(tgt.expert_policy, expert)
    # value_gap: the expert's and the learner's plain values under r(s, a), from P0, the slow way.
    v_e = policy_value(world.mdp, expert, tgt.true_reward, state_action=True) @ world.mdp.initial
    v_l = policy_value(world.mdp, exp.learner.stats.policy, tgt.true_reward, state_action=True) @ world.mdp.initial
    assert torch.allclose(hist["value_gap"][-1], v_e - v_l, atol=1e-9)
    # mu_dist of the ragged task 0 = {0, 2} is the mean over its two start states.
    mu = feature_expectations(world.mdp, exp.learner.stats.policy)  # (R, S, d)
    ref = ((mu[:, [0, 2]] - tgt.mu_star[[0, 2]]).norm(dim=-1)).mean(-1)
    assert torch.allclose(hist["mu_dist_T0"][-1], ref, atol=1e-9)
    assert set(hist["task"][1:].unique().tolist()) <= {0, 1}  # the start distribution is the tasks'
    assert torch.equal(world.mdp.initial > 0, torch.tensor([s in (0, 2, 6) for s in range(9)]))


def test_lambda_star_of_a_state_action_expert_is_the_best_linear_fit(tmp_path):
    exp = build_experiment({"env": {"name": "npz", "path": str(state_action_world(tmp_path / "M.npz"))},
                            "runs": 1, "steps": 1})
    mdp, tgt = exp.world.mdp, exp.target
    # At lambda* the linear soft policy's feature expectations from P0 match the expert's.
    pi = soft_value_iteration(mdp, tgt.lam_star @ mdp.features_masked.T).policy
    gap = mdp.initial @ (feature_expectations(mdp, pi) - feature_expectations(mdp, tgt.expert_policy))
    assert gap.norm() < 1e-6


# ------------------------------------------------------------------------ aitl-fit


def sampled_demos(path: Path, n: int = 200, horizon: int = 150, scale: float = 2.0) -> Path:
    world = TabularWorld.from_mdp(grid_mdp(), true_weights=W)
    demos = sample_trajectories(world.mdp, world.expert_policy(scale=scale), world.start_states.repeat(n // 3 + 1)[:n],
                                horizon=horizon, generator=torch.Generator().manual_seed(0))
    save_demonstrations(path, demos)
    return path


def test_fit_cli_meets_the_optimality_condition(tmp_path):
    from torch_aitl.demonstrations import load_demonstrations

    m = write_world(tmp_path / "M.npz", weights=False)
    d = sampled_demos(tmp_path / "D.npz")
    out = tmp_path / "out"
    res = run(["env=npz", f"env.path={m}", f"demos={d}", f"hydra.run.dir={out}", "logging.progress=false"], tmp_path,
              module="torch_aitl.app.fit")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == f"outputs: {out}"
    for f in ("reward.npz", "metrics.csv", "summary.json", "fit.png", "tensorboard"):
        assert (out / f).exists(), f
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] and set(summary["weights"]) == {"goal", "lava"}
    rows = read_rows(out / "metrics.csv")
    assert [int(r["iteration"]) for r in rows] == list(range(len(rows)))
    # MCE optimality, checked from the files alone: the written policy's feature expectations from
    # the demonstrations' start states equal their empirical discounted feature counts (to tol).
    mdp = grid_mdp()
    demos = load_demonstrations(d, mdp)
    with np.load(out / "reward.npz") as f:
        policy, weights, reward = (torch.from_numpy(f[k]) for k in ("policy", "weights", "reward"))
    assert torch.allclose(reward, mdp.features_masked @ weights)
    p0 = torch.bincount(demos.start_states, minlength=9).double() / len(demos)
    gap = discounted_feature_counts(mdp, demos).mean(0) - p0 @ feature_expectations(mdp, policy)
    assert gap.norm() <= 1e-7 + 1e-9


def test_fit_cli_bad_input_exits_2_with_one_line(tmp_path):
    m = write_world(tmp_path / "M.npz")
    res = run(["env=npz", f"env.path={m}", "demos=nowhere.npz", f"hydra.run.dir={tmp_path / 'x'}"], tmp_path,
              module="torch_aitl.app.fit")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: demos='nowhere.npz' is invalid"), res.stderr


@pytest.mark.parametrize("over, key", [
    ({}, "demos"),  # mandatory
    ({"fit": {"optimizer": "newton"}}, "fit.optimizer"),
    ({"fit": {"features": "x.npy"}}, "fit.features"),  # only with fit.state_action=true
    ({"fit": {"l2": -1.0}}, "fit.l2"),
    ({"reward": {"name": "mlp"}, "fit": {"state_action": True}}, "fit.state_action"),
])
def test_fit_config_bad_values_are_named(tmp_path, over, key):
    from torch_aitl.app.fit import load_fit_config

    m = str(write_world(tmp_path / "M.npz", weights=False))  # a fit needs no expert
    cfg = {"env": {"name": "npz", "path": m}, **({"demos": "D.npz"} if key != "demos" else {}), **over}
    with pytest.raises(ConfigError, match=f"^{key}="):
        load_fit_config(cfg)
    assert load_fit_config({"env": {"name": "npz", "path": m}, "demos": "D.npz"}).fit.tol == 1e-7


def test_fit_cli_on_the_car_world(tmp_path):
    from torch_aitl.envs import make_car_world

    world = make_car_world(0)
    expert = soft_value_iteration(world.mdp, 10 * world.reward()).policy
    starts = torch.nonzero(world.mdp.initial > 0).squeeze(-1).repeat(3)
    save_demonstrations(tmp_path / "D.npz", sample_trajectories(world.mdp, expert, starts, horizon=world.horizon,
                                                                generator=torch.Generator().manual_seed(0)))
    out = tmp_path / "out"
    res = run(["env=car", f"demos={tmp_path / 'D.npz'}", "fit.max_iter=5", f"hydra.run.dir={out}", *QUIET], tmp_path,
              module="torch_aitl.app.fit")
    assert res.returncode == 0, res.stderr
    with np.load(out / "reward.npz") as f:
        assert f["weights"].shape == (10,) and f["reward"].shape == (world.mdp.num_states,)
    rows = read_rows(out / "metrics.csv")
    assert float(rows[-1]["log_likelihood"]) > float(rows[0]["log_likelihood"])  # L-BFGS ascends


def test_fit_cli_unconverged_says_so_and_strict_exits_1(tmp_path):
    m = write_world(tmp_path / "M.npz", weights=False)
    d = sampled_demos(tmp_path / "D.npz", n=60, horizon=60)
    out = tmp_path / "out"
    res = run(["env=npz", f"env.path={m}", f"demos={d}", "fit.max_iter=2", "fit.strict=true", f"hydra.run.dir={out}",
               *QUIET, "logging.figures=false"], tmp_path, module="torch_aitl.app.fit")
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: the fit did not converge (max_iter)"), res.stderr
    assert "fit.l2" in lines[0] and "fit.max_iter" in lines[0]
    summary = json.loads((out / "summary.json").read_text())
    rows = read_rows(out / "metrics.csv")
    assert summary["converged"] is False and summary["stopped"] == "max_iter" and len(rows) == 3
    assert summary["grad_norm"] == float(rows[-1]["grad_norm"]) > 1e-7
    assert "fit.l2" in summary["advice"] and "fit.max_iter" in summary["advice"]


def test_fit_cli_divergence_is_one_line_about_the_fit_and_exits_2(tmp_path):
    # One feature per state on slippery FrozenLake: sampled state counts are no policy's, so with
    # l2 = 0 the weights run off to infinity (tests/test_fit.py shows the library's warning).
    gymnasium = pytest.importorskip("gymnasium")
    lake = TabularWorld.from_gymnasium(gymnasium.make("FrozenLake-v1"), gamma=0.9)
    demos = sample_trajectories(lake.mdp, lake.expert_policy("soft", scale=20.0), lake.start_states.repeat(50),
                                horizon=100, generator=torch.Generator().manual_seed(0))
    save_demonstrations(tmp_path / "D.npz", demos)
    out = tmp_path / "out"
    res = run(["env=gym", "env.id=FrozenLake-v1", "env.gamma=0.9", f"demos={tmp_path / 'D.npz'}", f"hydra.run.dir={out}",
               *QUIET, "logging.figures=false"], tmp_path, module="torch_aitl.app.fit")
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: the fit diverged: the parameters' norm reached"), res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped"] == "diverged" and summary["converged"] is False


def test_fit_cli_finite_horizon_from_imitation_and_episode_files(tmp_path):
    """``fit.horizon=H`` with demonstrations in imitation's .npz (found by ``demos_format=auto``) and
    as (obs, acts) episodes: the H-step MCE condition, checked from the files alone, and the two
    formats give the very same fit."""
    from torch_aitl.evaluation import occupancy_from
    from torch_aitl.interop import save_imitation_npz

    H = 8
    mdp = grid_mdp(gamma=1.0)  # undiscounted: imitation's default, finite because of the horizon
    m = write_world(tmp_path / "M.npz", weights=False)
    with np.load(m) as f:
        np.savez(m, **{**dict(f), "gamma": np.array(1.0)})
    expert = soft_value_iteration(mdp, 2.0 * torch.tensor(W, dtype=torch.float64) @ mdp.features_masked.T,
                                  horizon=H).policy
    starts = torch.tensor([0, 2, 6]).repeat(40)
    demos = sample_trajectories(mdp, expert, starts, horizon=H, time_indexed=True,
                                generator=torch.Generator().manual_seed(0))
    save_imitation_npz(tmp_path / "traj.npz", demos)
    states, actions = demos.states.numpy(), demos.actions.numpy()
    np.savez(tmp_path / "episodes.npz", **{f"obs_{i}": states[i] for i in range(len(demos))},
             **{f"acts_{i}": actions[i] for i in range(len(demos))})
    outs = []
    for name, fmt, horizon in (("traj.npz", "auto", H), ("episodes.npz", "episodes", "finite")):
        out = tmp_path / name.split(".")[0]
        res = run(["env=npz", f"env.path={m}", f"env.horizon={H}", f"demos={tmp_path / name}", f"demos_format={fmt}",
                   f"fit.horizon={horizon}",
                   f"hydra.run.dir={out}", *QUIET, "logging.figures=false"], tmp_path, module="torch_aitl.app.fit")
        assert res.returncode == 0, res.stderr
        outs.append(out)
    summary = json.loads((outs[0] / "summary.json").read_text())
    assert summary["converged"] and summary["horizon"] == H and summary["gamma"] == 1.0
    with np.load(outs[0] / "reward.npz") as f, np.load(outs[1] / "reward.npz") as g:
        assert np.array_equal(f["weights"], g["weights"])
        policy = torch.from_numpy(f["policy"])
    assert policy.shape == (H, 9, 5)
    p0 = torch.bincount(starts, minlength=9).double() / len(starts)
    mu_fit = occupancy_from(mdp, policy, p0, horizon=H) @ mdp.features_masked
    assert (discounted_feature_counts(mdp, demos).mean(0) - mu_fit).norm() <= 1e-7 + 1e-9


def test_the_pages_python_runs(tmp_path, monkeypatch):
    """docs/own-mdp-cli.md's python blocks, in order, given an MDP and demonstrations on disk."""
    import re
    import warnings

    blocks = re.findall(r"^```python\n(.*?)```", (ROOT / "docs" / "own-mdp-cli.md").read_text(), flags=re.S | re.M)
    assert len(blocks) == 2
    monkeypatch.chdir(tmp_path)
    sampled_demos(tmp_path / "D.npz", n=30, horizon=60)
    ns = {"mdp": grid_mdp()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a network fit of few iterations may warn nothing, or not converge
        for code in blocks:
            exec(compile(code, "docs/own-mdp-cli.md", "exec"), ns)
    assert ns["world"].true_weights.tolist() == [1.0, -0.5] and ns["world"].feature_names == ("goal", "lava")
    assert (tmp_path / "out" / "reward.npz").exists() and ns["result"].iterations == 100


def test_an_interrupted_run_on_a_world_with_cycles_resumes_to_identical_metrics(tmp_path, monkeypatch):
    """The learner's soft VI warm start (and the limited-feedback teacher's) is in the checkpoint:
    a run stopped by SIGTERM at step 6 and resumed writes byte for byte the metrics of a run never
    stopped."""
    import os
    import signal

    from hydra import compose, initialize_config_dir

    from torch_aitl.app import checkpoints, runner

    m = write_world(tmp_path / "M.npz")
    for teacher in (["teacher=assistive"], ["teacher=assistive", "teacher.feedback=rollouts"]):
        over = ["env=npz", f"env.path={m}", *teacher, "runs=3", "steps=12", "logging.flush_every=4",
                "logging.figures=false", *QUIET]

        def cfg(extra=()):
            with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
                return compose("config", overrides=[*over, *extra])

        full, cut = tmp_path / f"full{len(teacher)}", tmp_path / f"cut{len(teacher)}"
        runner.run(cfg(), str(full))
        build = runner.build_experiment

        def build_and_arm(*a, **kw):
            exp = build(*a, **kw)
            inner = exp._teach

            def armed():
                out = inner()
                if exp.t == 6:
                    os.kill(os.getpid(), signal.SIGTERM)  # handled at the end of the step
                return out

            exp._teach = armed
            return exp

        with monkeypatch.context() as mp:
            mp.setattr(runner, "build_experiment", build_and_arm)
            out = runner.run(cfg(), str(cut))
        assert out["interrupted"] and out["step"] == 6
        state = checkpoints.load_checkpoint(str(cut / "checkpoint.pt"))
        assert "V" in state["learner"]  # the warm start travels
        runner.run(cfg([f"resume={cut}"]), str(cut), overrides=[f"resume={cut}"])
        assert (cut / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()


def test_a_gymnasium_world_that_cannot_be_made_or_has_no_table_is_refused_naming_env_id(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium")
    with pytest.raises(ConfigError, match=r"^env.id='Nope-v9' is invalid; expected an id gymnasium.make accepts"):
        load_config({"env": {"name": "gym", "id": "Nope-v9"}})
    with pytest.raises(ConfigError, match=r"^env.id='CartPole-v1' is invalid; expected a toy-text environment with a "
                                          r"transition table env.unwrapped.P"):
        load_config({"env": {"name": "gym", "id": "CartPole-v1"}})
    np.save(tmp_path / "phi.npy", np.ones((5, 2)))
    with pytest.raises(ConfigError, match=r"^env.features=.* expected an \(S, d\) array with S = 16 \(the states of "
                                          r"FrozenLake-v1\)"):
        load_config({"env": {"name": "gym", "id": "FrozenLake-v1", "features": str(tmp_path / "phi.npy")}})
    with pytest.raises(ConfigError, match=r"^env.tasks\[0\]=\[16\] is invalid; expected state indices in 0..15"):
        load_config({"env": {"name": "gym", "id": "FrozenLake-v1", "tasks": [[16]]}})
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # not installed: the install hint, not a failed make
    with pytest.raises(ConfigError, match=r"env=gym needs gymnasium, which is not installed"):
        load_config({"env": {"name": "gym", "id": "FrozenLake-v1"}})
