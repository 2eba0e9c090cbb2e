"""ObjectWorld (torch_aitl.envs.objectworld): its dynamics, features and reward against slow
per-cell loops, seeding and transfer layouts, bad options, and env=objectworld."""

import math

import numpy as np
import pytest
import torch

from torch_aitl.config import ConfigError, load_config
from torch_aitl.envs import make_world
from torch_aitl.envs.benchmark_grid import ACTIONS
from torch_aitl.envs.objectworld import far, make_objectworld

STEP = {"stay": (0, 0), "up": (-1, 0), "down": (1, 0), "left": (0, -1), "right": (0, 1)}


def dense(mdp):
    """``T[s, a, s']`` summed from the successor lists."""
    S, A = mdp.num_states, mdp.num_actions
    T = torch.zeros(S, A, S, dtype=mdp.dtype)
    return T.scatter_add_(2, mdp.next_states, mdp.next_probs)


def loop_transitions(n, slip):
    """``T[s, a, s']`` the obvious way: the action happens w.p. 1 - slip, else a uniform one."""
    T = np.zeros((n * n, 5, n * n))
    for r in range(n):
        for c in range(n):
            for a in range(5):
                for b, name in enumerate(ACTIONS):
                    p = (1 - slip) * (a == b) + slip / 5
                    rr, cc = r + STEP[name][0], c + STEP[name][1]
                    if not (0 <= rr < n and 0 <= cc < n):
                        rr, cc = r, c
                    T[r * n + c, a, rr * n + cc] += p
    return T


def loop_distances(world):
    """``(S, 2C)`` nearest-object distances per outer then inner colour, one cell and object at a time."""
    n, C = world.grid_shape[0], world.options["colours"]
    lay = world.layout
    out = np.zeros((n * n, 2 * C))
    for s in range(n * n):
        r, c = divmod(s, n)
        for k, colours in enumerate([lay["outer"]] * C + [lay["inner"]] * C):
            want = k % C
            best = far(n)
            for (orow, ocol), col in zip(lay["cells"], colours):
                if col == want:
                    best = min(best, math.hypot(r - orow, c - ocol))
            out[s, k] = best
    return out


def loop_reward(dist):
    """The rule of Levine et al. per cell: +1 near outer 0 (<= 3) and outer 1 (<= 2), -1 near outer 0 only."""
    out = []
    for row in dist:
        near0, near1 = row[0] <= 3, row[1] <= 2
        out.append(1.0 if near0 and near1 else -1.0 if near0 else 0.0)
    return np.array(out)


def test_dynamics_match_a_loop():
    w = make_objectworld(5, num_objects=4, slip=0.3)
    assert w.mdp.num_states == 25 and w.mdp.num_actions == 5 and not bool(w.mdp.terminal.any())
    np.testing.assert_allclose(dense(w.mdp).numpy(), loop_transitions(5, 0.3), atol=1e-12)
    np.testing.assert_allclose(w.mdp.initial.numpy(), np.full(25, 1 / 25))


@pytest.mark.parametrize("seed", [0, 3])
def test_features_and_reward_match_a_per_cell_loop(seed):
    w = make_objectworld(9, colours=3, num_objects=6, layout_seed=seed)
    dist = loop_distances(w)
    np.testing.assert_allclose(w.mdp.features.numpy(), dist, atol=1e-12)
    np.testing.assert_array_equal(w.true_reward().numpy(), loop_reward(dist[:, :3]))
    assert w.true_weights is None and w.feature_names[0] == "dist_outer0" and len(w.feature_names) == 6


def test_discrete_features_are_the_thresholded_distances():
    w = make_objectworld(6, num_objects=5, features="discrete", layout_seed=1)
    dist = loop_distances(w)
    phi = w.mdp.features.numpy()
    assert phi.shape == (36, 4 * 6)
    for s in range(36):
        for k in range(4):
            for t in range(1, 7):
                assert phi[s, k * 6 + t - 1] == float(dist[s, k] <= t)
    assert w.feature_names[5] == "outer0<=6"


def test_the_reward_is_not_linear_in_the_features():
    w = make_objectworld(16, num_objects=20)
    X = torch.cat([w.mdp.features, torch.ones(256, 1)], -1)
    r = w.true_reward()
    fit = torch.linalg.lstsq(X, r.unsqueeze(-1)).solution.squeeze(-1)
    assert float((X @ fit - r).norm()) > 0.1 * float(r.norm())
    assert bool((r > 0).any()) and bool((r < 0).any())


def test_layout_seed_and_transfer_worlds():
    a, b = make_objectworld(8, num_objects=6, layout_seed=2), make_objectworld(8, num_objects=6, layout_seed=2)
    assert torch.equal(a.mdp.features, b.mdp.features)
    c = a.redraw(7)
    assert c.layout_seed == 7 and c.options == a.options
    assert not torch.equal(c.mdp.features, a.mdp.features)
    assert torch.equal(c.mdp.features, make_objectworld(8, num_objects=6, layout_seed=7).mdp.features)


def test_missing_colour_is_far():
    w = make_objectworld(4, colours=4, num_objects=1)
    present = int(w.layout["outer"][0])
    phi = w.mdp.features
    assert all(bool((phi[:, c] == far(4)).all()) for c in range(4) if c != present)
    assert bool((w.true_reward() <= 0).all())  # colours 0 and 1 cannot both be near


@pytest.mark.parametrize("kwargs, match", [
    (dict(colours=1), "colours"), (dict(num_objects=50), "num_objects"), (dict(features="raw"), "features"),
    (dict(slip=1.5), "slip"), (dict(gamma=1.0), "gamma"),
])
def test_bad_options_name_the_option(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_objectworld(4, **{"num_objects": 3, **kwargs})


def test_env_objectworld_config():
    c = load_config({"env": {"name": "objectworld", "size": 6, "num_objects": 4, "layout_seed": 3}})
    assert c.init_tasks == [] and c.learner.radius == 1000.0
    w = make_world(c.env)
    assert torch.equal(w.mdp.features, make_objectworld(6, num_objects=4, layout_seed=3).mdp.features)
    assert c.env.num_tasks() == 36 == w.num_tasks
    assert c.env.max_feature_norm() >= float(w.mdp.features.norm(dim=-1).max())
    assert torch.equal(w.task_starts([3, 5]).reshape(-1), torch.tensor([3, 5]))
    with pytest.raises(ConfigError, match="num_objects"):
        load_config({"env": {"name": "objectworld", "size": 2, "num_objects": 5}})
    with pytest.raises(ConfigError, match="features"):
        load_config({"env": {"name": "objectworld", "features": "raw"}})
