"""BinaryWorld (torch_aitl.envs.binaryworld): features and reward against a per-cell loop, the
grid's border, seeding, bad options, and env=binaryworld."""

import numpy as np
import pytest
import torch

from torch_aitl.config import load_config
from torch_aitl.envs import make_world
from torch_aitl.envs.binaryworld import make_binaryworld


def loop_features(blue):
    """``(S, 9)`` each cell's 3 x 3 neighbourhood, row-major, outside the grid red (0)."""
    n = blue.shape[0]
    out = np.zeros((n * n, 9))
    for r in range(n):
        for c in range(n):
            k = 0
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    out[r * n + c, k] = float(0 <= rr < n and 0 <= cc < n and bool(blue[rr, cc]))
                    k += 1
    return out


@pytest.mark.parametrize("seed, p", [(0, 0.5), (4, 0.6)])
def test_features_and_reward_match_a_per_cell_loop(seed, p):
    w = make_binaryworld(7, p_blue=p, layout_seed=seed)
    phi = loop_features(w.layout["blue"])
    np.testing.assert_array_equal(w.mdp.features.numpy(), phi)
    counts = phi.sum(1)
    ref = [1.0 if k == 4 else -1.0 if k == 5 else 0.0 for k in counts]
    np.testing.assert_array_equal(w.true_reward().numpy(), ref)
    assert w.true_weights is None and w.feature_names[4] == "nb_+0+0"


def test_border_counts_outside_as_red():
    w = make_binaryworld(3, p_blue=1.0)  # every cell blue: corners see 4, edges 6, the centre 9
    counts = w.mdp.features.sum(-1).reshape(3, 3)
    assert counts.tolist() == [[4, 6, 4], [6, 9, 6], [4, 6, 4]]
    assert w.true_reward().reshape(3, 3).tolist() == [[1, 0, 1], [0, 0, 0], [1, 0, 1]]


def test_both_signs_occur_and_seeds_differ():
    w = make_binaryworld(16)
    r = w.true_reward()
    assert bool((r > 0).any()) and bool((r < 0).any())
    assert not torch.equal(w.redraw(1).mdp.features, w.mdp.features)
    assert torch.equal(make_binaryworld(16).mdp.features, w.mdp.features)


def test_bad_options_name_the_option():
    with pytest.raises(ValueError, match="p_blue"):
        make_binaryworld(4, p_blue=2.0)
    with pytest.raises(ValueError, match="size"):
        make_binaryworld(0)


def test_env_binaryworld_config():
    c = load_config({"env": {"name": "binaryworld", "size": 5, "layout_seed": 2}})
    w = make_world(c.env)
    assert torch.equal(w.mdp.features, make_binaryworld(5, layout_seed=2).mdp.features)
    assert c.env.feature_names() == w.feature_names and c.init_tasks == []
