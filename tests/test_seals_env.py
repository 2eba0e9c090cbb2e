"""``env=seals``: seals' tabular environments as worlds (torch_aitl/envs/seals_env.py, seals_config.py).

A hand-built stand-in with seals' ``TabularModelPOMDP`` attributes tests the world without seals;
the real environments (seals is the optional extra ``seals``) skip when it is not installed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from torch_aitl.config import ConfigError, load_config
from torch_aitl.envs.seals_env import seals_world

ROOT = Path(__file__).resolve().parents[1]


def chain_model(horizon=4, reward=None, observations=True):
    """Three states in a line; action 0 stays, action 1 moves right (the last state stays)."""
    T = np.zeros((3, 2, 3))
    for s in range(3):
        T[s, 0, s] = 1.0
        T[s, 1, min(s + 1, 2)] = 1.0
    model = SimpleNamespace(transition_matrix=T, reward_matrix=np.array([0.0, 0.5, 1.0]) if reward is None else reward,
                            initial_state_dist=np.array([1.0, 0.0, 0.0]), horizon=horizon)
    if observations:
        model.observation_matrix = np.array([[1.0, 0.0], [1.0, 1.0], [1.0, 2.0]])  # (bias, position)
    return model


def test_a_stand_in_model_is_a_world_with_its_tables_horizon_and_reward():
    model = chain_model()
    world = seals_world(model)
    assert torch.equal(world.mdp.transitions, torch.from_numpy(model.transition_matrix))
    assert world.mdp.gamma == 1.0 and world.horizon == 4 and world.finite_horizon == 4
    assert torch.equal(world.observations, torch.from_numpy(model.observation_matrix))
    # reward = 0.5 * position, linear in the observation features: the weights are found
    assert torch.allclose(world.true_weights, torch.tensor([0.0, 0.5], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(world.true_reward(), torch.from_numpy(model.reward_matrix))
    # a reward that is not linear in them: no weights, the table itself
    bent = seals_world(chain_model(reward=np.array([0.0, 1.0, 0.0])))
    assert bent.true_weights is None and bent.true_reward().tolist() == [0.0, 1.0, 0.0]
    # without observations: one-hot states, a weight per state
    onehot = seals_world(chain_model(observations=False))
    assert onehot.mdp.num_features == 3 and onehot.observations is None
    assert torch.allclose(onehot.true_weights, torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64))


def test_the_horizon_comes_from_the_time_limit_when_the_model_has_none():
    model = chain_model(horizon=None)
    env = SimpleNamespace(unwrapped=model, spec=SimpleNamespace(id="chain", max_episode_steps=7))
    world = seals_world(env)
    assert world.horizon == world.finite_horizon == 7 and world.name == "chain"
    assert seals_world(env, horizon=3).finite_horizon == 3
    with pytest.raises(ValueError, match="^horizon: "):
        seals_world(model)


def test_without_seals_env_seals_is_a_one_line_config_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "seals", None)  # import seals now raises ImportError
    with pytest.raises(ConfigError, match=r'^env=seals needs seals, which is not installed: pip install -e "\.\[seals\]"$'):
        load_config({"env": {"name": "seals", "id": "seals/CliffWorld7x4-v0"}})


# ---------------------------------------------------------------------------- real seals

seals = pytest.importorskip("seals", reason="seals not installed (the optional extra: pip install -e '.[seals]')")


def test_every_tabular_seals_environment_is_a_world_of_its_own_tables():
    from torch_aitl.envs.seals_env import make_seals, tabular_seals_ids

    ids = tabular_seals_ids()
    assert {"seals/CliffWorld7x4-v0", "seals/Random-v0", "seals/Branching-v0", "seals/RiskyPath-v0"} <= set(ids)
    for env_id in ids:
        if "100x20" in env_id:
            continue  # 2000 states: the same code, a minute of set-up
        env = make_seals(env_id)
        model = env.unwrapped
        world = seals_world(env_id)
        T = np.asarray(model.transition_matrix, dtype=np.float64)
        assert np.abs(world.mdp.transitions.numpy() - T).max() <= 1e-7, env_id  # float32 tables renormalised
        assert np.allclose(world.true_reward().numpy(), np.asarray(model.reward_matrix), atol=1e-9), env_id
        assert world.horizon == (model.horizon or env.spec.max_episode_steps), env_id


def test_config_refuses_an_environment_without_tables():
    with pytest.raises(ConfigError, match="^env.id='seals/CartPole-v0' is invalid; expected a seals tabular"):
        load_config({"env": {"name": "seals", "id": "seals/CartPole-v0"}})
    with pytest.raises(ConfigError, match="^env.id='seals/Nope-v0' is invalid"):
        load_config({"env": {"name": "seals", "id": "seals/Nope-v0"}})


def test_fit_command_on_cliffworld_from_an_imitation_file(tmp_path):
    """``aitl-fit env=seals env.id=seals/CliffWorld7x4-v0 demos=<imitation file>``: the world's
    9-step model by default, vector observations mapped back to states, the H-step MCE condition
    (with l2: ``mu^D - mu^pi = l2 w``) from the files alone."""
    from torch_aitl.demonstrations import discounted_feature_counts, sample_trajectories
    from torch_aitl.evaluation import occupancy_from
    from torch_aitl.interop import save_imitation_npz
    from torch_aitl.planning import soft_value_iteration

    world = seals_world("seals/CliffWorld7x4-v0")
    H, mdp = world.horizon, world.mdp
    expert = soft_value_iteration(mdp, 5 * world.true_reward(), horizon=H).policy
    demos = sample_trajectories(mdp, expert, world.start_states.repeat(60), horizon=H, time_indexed=True,
                                generator=torch.Generator().manual_seed(0))
    save_imitation_npz(tmp_path / "cliff.npz", demos, observations=world.observations)
    out, l2 = tmp_path / "out", 0.01
    res = subprocess.run([sys.executable, "-m", "torch_aitl.app.fit", "env=seals", "env.id=seals/CliffWorld7x4-v0",
                          f"demos={tmp_path / 'cliff.npz'}", f"fit.l2={l2}", f"hydra.run.dir={out}",
                          "logging.progress=false", "logging.tensorboard=false"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=600, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip() == ""  # no warnings (seals' own float32 Box note is silenced)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] and summary["horizon"] == H == 9 and summary["gamma"] == 1.0
    with np.load(out / "reward.npz") as f:
        policy, w = torch.from_numpy(f["policy"]), torch.from_numpy(f["weights"])
    assert policy.shape == (H, 28, 4)
    p0 = torch.bincount(demos.start_states, minlength=28).double() / len(demos)
    gap = discounted_feature_counts(mdp, demos).mean(0) - occupancy_from(mdp, policy, p0, horizon=H) @ mdp.features_masked
    assert (gap - l2 * w).norm() <= 1e-7 + 1e-9
