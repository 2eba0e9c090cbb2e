"""rewards.ConvReward: a per-cell loop reference, its use through FunctionalReward, bad arguments."""

import math

import pytest
import torch

from torch_aitl.envs.binaryworld import make_binaryworld
from torch_aitl.rewards import ConvReward, FunctionalReward


def loop_conv_reward(module, phi, rows, cols):
    """One hidden 3 x 3 convolution (zero padding) then a 1 x 1 output, cell by cell."""
    conv, out = module.net[0], module.net[2]  # read as plain numbers (no autograd)
    W, b, w2, b2 = conv.weight.detach(), conv.bias.detach(), out.weight[0, :, 0, 0].detach(), out.bias[0].detach()
    r = torch.zeros(rows * cols, dtype=phi.dtype)
    for i in range(rows):
        for j in range(cols):
            h = []
            for c in range(W.shape[0]):
                z = float(b[c])
                for ch in range(W.shape[1]):
                    for di in (-1, 0, 1):
                        for dj in (-1, 0, 1):
                            if 0 <= i + di < rows and 0 <= j + dj < cols:
                                z += float(W[c, ch, di + 1, dj + 1]) * float(phi[(i + di) * cols + j + dj, ch])
                h.append(math.tanh(z))
            r[i * cols + j] = float(b2) + sum(float(w2[c]) * h[c] for c in range(len(h)))
    return r


def test_matches_a_per_cell_loop_on_a_rectangular_grid():
    torch.manual_seed(0)
    phi = torch.randn(3 * 4, 2)
    m = ConvReward(2, (3, 4), channels=[3]).double()
    assert torch.allclose(m(phi), loop_conv_reward(m, phi, 3, 4), atol=1e-12)


def test_through_functional_reward_on_all_rows():
    w = make_binaryworld(5)
    torch.manual_seed(1)
    m = ConvReward(9, w.grid_shape, channels=[4]).double()
    fn = FunctionalReward(m, w.mdp)
    assert not fn.rowwise  # a cell's reward reads its neighbours
    theta = fn.theta0.expand(2, -1).clone()
    theta[1] += 0.1
    r = fn(theta)
    assert r.shape == (2, 25) and torch.allclose(r[0], m(w.mdp.features), atol=1e-12)


@pytest.mark.parametrize("kwargs, match", [(dict(kernel=2), "kernel"), (dict(channels=[0]), "channels"),
                                           (dict(activation="nope"), "activation"), (dict(grid_shape=(3,)), "grid_shape")])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ConvReward(2, **{"grid_shape": (3, 3), **kwargs})


def test_wrong_number_of_cells():
    with pytest.raises(ValueError, match="3 x 3"):
        ConvReward(2, (3, 3))(torch.zeros(8, 2))


def test_inputs_select_the_channels():
    torch.manual_seed(2)
    phi = torch.randn(9, 3)
    m = ConvReward(3, (3, 3), channels=[2], inputs=[1]).double()
    assert m.net[0].in_channels == 1
    assert torch.allclose(m(phi), loop_conv_reward(m, phi[:, [1]], 3, 3), atol=1e-12)
    with pytest.raises(ValueError, match="inputs"):
        ConvReward(3, (3, 3), inputs=[3])
