"""Tests for torch_aitl/envs/gym_env.py: the car world as a gymnasium environment."""

import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from torch_aitl import soft_value_iteration
from torch_aitl.envs import gym_env
from torch_aitl.envs.gym_env import make_car_env
from torch_aitl.mdp_io import mdp_from_gymnasium


@pytest.fixture
def gym():
    return pytest.importorskip("gymnasium")


def _episode(env, seed, actions):
    obs, info = env.reset(seed=seed)
    states, rewards, flags = [info["state"]], [], []
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        states.append(info["state"])
        rewards.append(r)
        flags.append((terminated, truncated))
        if terminated:
            break
    return states, rewards, flags


def test_missing_gymnasium_raises_install_hint(monkeypatch):
    gym_env._env_class.cache_clear()
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # `import gymnasium` now fails
    try:
        with pytest.raises(ImportError, match=r'pip install -e "\.\[gym\]"'):
            make_car_env()
        with pytest.raises(ImportError, match=r'pip install -e "\.\[gym\]"'):
            gym_env.CarWorldEnv
    finally:
        gym_env._env_class.cache_clear()


def test_importing_never_imports_gymnasium():
    code = (
        "import sys, torch_aitl, torch_aitl.mdp_io, torch_aitl.envs, torch_aitl.envs.gym_env\n"
        "torch_aitl.mdp_io.mdp_from_gymnasium({0: {0: [(1.0, 0, 0.0, False)]}})\n"
        "assert 'gymnasium' not in sys.modules, 'gymnasium was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("observation", ["state", "features"])
def test_check_env_passes(gym, observation):
    from gymnasium.utils.env_checker import check_env

    env = make_car_env(observation=observation, render_mode="ansi", seed=2, slip=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Except the "no spec" notice: the env is deliberately not registered with gymnasium.
        warnings.filterwarnings("ignore", message=".*not having a spec.*")
        check_env(env)
    assert isinstance(env, gym_env.CarWorldEnv) and isinstance(env, gym.Env)


def test_nothing_registered_at_import(gym):
    assert not any(str(spec.entry_point).startswith("torch_aitl") for spec in gym.registry.values())


def test_episode_takes_exactly_ten_steps_and_pays_the_true_reward(gym):
    env = make_car_env(seed=1)
    world = env.unwrapped.world
    reward = world.reward()
    rng = np.random.default_rng(0)
    for episode in range(20):
        states, rewards, flags = _episode(env, episode, rng.integers(0, 3, size=50).tolist())
        assert len(rewards) == 10 == world.horizon
        assert flags == [(False, False)] * 9 + [(True, False)]
        assert states[0] in world.start_states.tolist() and states[-1] == world.terminal_state
        torch.testing.assert_close(torch.tensor(rewards), reward[states[:-1]])
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(1)


@pytest.mark.parametrize("sparse", [False, True])
def test_seeding_is_reproducible(gym, sparse):
    actions = [0, 1, 2, 1, 0, 2, 2, 1, 0, 1]
    env_a, env_b = make_car_env(slip=0.5, sparse=sparse), make_car_env(slip=0.5, sparse=sparse)  # stochastic moves
    runs_a = [_episode(env_a, seed, actions) for seed in range(10)]
    runs_b = [_episode(env_b, seed, actions) for seed in range(10)]
    assert runs_a == runs_b
    assert len({tuple(states) for states, _, _ in runs_a}) > 1  # different seeds differ
    # Unseeded resets continue the seeded stream, also reproducibly.
    env_a.reset(seed=123)
    env_b.reset(seed=123)
    assert [env_a.reset()[0] for _ in range(5)] == [env_b.reset()[0] for _ in range(5)]


def test_feature_observations_and_start_option(gym):
    env = make_car_env(observation="features", seed=0)
    world = env.unwrapped.world
    start = world.state_index(6, 0, "a")
    obs, info = env.reset(seed=0, options={"start_state": start})
    assert info["state"] == start and info["task"] == 6
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs, world.mdp.features[start].numpy().astype(np.float32))
    obs, *_ = env.step(2)
    np.testing.assert_array_equal(obs, world.mdp.features[world.state_index(6, 1, "b")].numpy().astype(np.float32))
    with pytest.raises(ValueError, match=r"options\['start_state'\]"):
        env.reset(options={"start_state": 999})


def test_render_and_argument_errors(gym):
    env = make_car_env(render_mode="ansi")
    world = env.unwrapped.world
    env.reset(seed=0, options={"start_state": world.state_index(2, 0, "a")})
    env.step(2)
    text = env.render()
    assert text.startswith(world.render()) and text.endswith("step 1: state 43 = task T2 lane 2 row 1 column b")
    assert make_car_env().render() is None
    with pytest.raises(ValueError, match="render_mode"):
        make_car_env(render_mode="human")
    with pytest.raises(ValueError, match="observation"):
        make_car_env(observation="pixels")
    with pytest.raises(ValueError, match="action"):
        env.step(3)
    with pytest.raises(RuntimeError, match="before reset"):
        make_car_env().step(0)
    assert make_car_env(world=world).unwrapped.world is world
    with pytest.raises(ValueError, match="either world or make_car_world arguments"):
        make_car_env(world=world, seed=1)


@pytest.mark.parametrize("sparse", [False, True])
def test_P_table_round_trips_to_the_car_world_mdp(gym, sparse):
    env = make_car_env(seed=4, slip=0.2, sparse=sparse)
    world = env.unwrapped.world
    mdp, reward = mdp_from_gymnasium(env, features=world.mdp.features, gamma=world.mdp.gamma, state_reward=True)
    torch.testing.assert_close(mdp.transitions, world.mdp.dense_transitions())
    assert torch.equal(mdp.terminal, world.mdp.terminal)
    torch.testing.assert_close(mdp.initial, world.mdp.initial)
    torch.testing.assert_close(reward, world.reward())
    torch.testing.assert_close(soft_value_iteration(mdp, reward).V, soft_value_iteration(world.mdp, world.reward()).V)
