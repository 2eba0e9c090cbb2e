"""seals-style tabular models, imitation's trajectories and gymnasium episodes as inputs (no imitation needed)."""

import numpy as np
import pytest
import torch

from torch_aitl.demonstrations import sample_trajectories
from torch_aitl.interop import (demonstrations_from_episodes, demonstrations_from_imitation, mdp_from_tabular_model,
                                save_imitation_npz, to_imitation)
from torch_aitl.planning import soft_value_iteration


class StandIn:
    """The attributes of seals' TabularModelPOMDP, built here (a float32 random MDP, as seals' are)."""

    def __init__(self, S=6, A=2, obs_dim=3, horizon=8, reward_ndim=1, seed=0):
        rng = np.random.default_rng(seed)
        T = rng.random((S, A, S)).astype(np.float32)
        self.transition_matrix = T / T.sum(-1, keepdims=True)
        self.reward_matrix = rng.standard_normal((S, A, S)[:reward_ndim]).astype(np.float32)
        self.initial_state_dist = np.full(S, 1 / S, dtype=np.float32)
        self.horizon = horizon
        self.observation_matrix = rng.standard_normal((S, obs_dim))


def test_mdp_from_tabular_model_reads_the_tables_and_renormalises_float32_rows():
    m = StandIn()
    tm = mdp_from_tabular_model(m)
    assert tm.horizon == 8 and tm.mdp.gamma == 1.0 and tm.mdp.dtype == torch.float64
    assert float((tm.mdp.transitions.sum(-1) - 1).abs().max()) < 1e-15
    assert np.allclose(tm.mdp.transitions.numpy(), m.transition_matrix, atol=1e-7)
    assert np.allclose(tm.mdp.features.numpy(), m.observation_matrix)  # a POMDP's observations are its features
    assert tm.reward.shape == (6,) and np.allclose(tm.reward.numpy(), m.reward_matrix)
    # an (S, A, S) reward becomes its expectation over next states
    m3 = StandIn(reward_ndim=3)
    r3 = mdp_from_tabular_model(m3).reward
    assert r3.shape == (6, 2)
    assert abs(float(r3[1, 0]) - sum(float(m3.transition_matrix[1, 0, j] * m3.reward_matrix[1, 0, j]) for j in range(6))) < 1e-6
    with pytest.raises(TypeError, match=r"without \['horizon'\]"):
        mdp_from_tabular_model(type("X", (), {"transition_matrix": 1, "reward_matrix": 1, "initial_state_dist": 1})())
    bad = StandIn()
    bad.reward_matrix = np.zeros(5)
    with pytest.raises(ValueError, match="reward_matrix: expected shape"):
        mdp_from_tabular_model(bad)


def _demos(tm, n=7):
    pi = soft_value_iteration(tm.mdp, tm.reward, horizon=tm.horizon).policy
    return sample_trajectories(tm.mdp, pi, torch.arange(n) % 6, horizon=tm.horizon, time_indexed=True,
                               generator=torch.Generator().manual_seed(0))


def test_imitation_npz_round_trip_and_vector_observations(tmp_path):
    tm = mdp_from_tabular_model(StandIn())
    demos = _demos(tm)
    path = tmp_path / "trajs.npz"
    save_imitation_npz(path, demos)
    back = demonstrations_from_imitation(str(path), mdp=tm.mdp)
    assert torch.equal(back.states, demos.states) and torch.equal(back.actions, demos.actions)
    # vector observations (seals' observation_matrix rows), mapped back to states
    obs = tm.mdp.features.numpy()
    save_imitation_npz(tmp_path / "vec.npz", demos, observations=obs)
    with pytest.raises(ValueError, match="are vectors; pass observations="):
        demonstrations_from_imitation(str(tmp_path / "vec.npz"))
    back = demonstrations_from_imitation(str(tmp_path / "vec.npz"), observations=obs)
    assert torch.equal(back.states, demos.states)


def test_trajectory_like_objects_and_gymnasium_episodes():
    class Traj:
        def __init__(self, obs, acts):
            self.obs, self.acts = obs, acts

    trajs = [Traj(np.array([0, 1, 2]), np.array([1, 0])), Traj(np.array([3]), np.array([], dtype=np.int64))]
    d = demonstrations_from_imitation(trajs)
    assert d.lengths.tolist() == [2, 0] and d.states.tolist() == [[0, 1, 2], [3, -1, -1]]
    assert d.actions.tolist() == [[1, 0], [-1, -1]]
    e = demonstrations_from_episodes([(np.array([0, 1, 2]), np.array([1, 0])), {"obs": [3], "acts": []}])
    assert torch.equal(e.states, d.states)
    with pytest.raises(ValueError, match=r"episode 0: expected L \+ 1 = 3 observations for L = 2 actions"):
        demonstrations_from_episodes([(np.array([0, 1]), np.array([1, 0]))])
    tm = mdp_from_tabular_model(StandIn())
    with pytest.raises(ValueError, match=r"state index 9 outside \[0, 6\)"):
        demonstrations_from_episodes([(np.array([0, 9]), np.array([1]))], mdp=tm.mdp)


def test_readers_that_need_an_extra_say_which(tmp_path):
    pytest.importorskip("numpy")
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        (tmp_path / "ds").mkdir()
        with pytest.raises(ImportError, match=r"needs pyarrow: pip install 'torch-aitl\[imitation\]'"):
            demonstrations_from_imitation(str(tmp_path / "ds"))
    try:
        import imitation  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match=r"to_imitation needs imitation"):
            to_imitation(_demos(mdp_from_tabular_model(StandIn())))
