"""BinaryWorld (Wulfmeier, Ondruska and Posner 2015, "Maximum Entropy Deep IRL"): a nonlinear IRL benchmark.

An ``n x n`` slippery grid (:mod:`~torch_aitl.envs.benchmark_grid`: 5 actions, a move replaced by
a uniformly random action with probability ``slip``, 0.3 by default) whose cells are each blue
with probability ``p_blue`` (1/2), else red, drawn from ``layout_seed``. A cell's features are
the colours of its 3 x 3 neighbourhood (``1`` blue, ``0`` red; row-major, the cell itself is
feature 4, ``nb_+0+0``; feature ``nb_{dr:+d}{dc:+d}`` is the cell at offset ``(dr, dc)``); neighbours outside the grid
count as red. With ``k(s)`` the number of blue cells among them, the true reward is

* ``+1`` where ``k(s) == 4``,
* ``-1`` where ``k(s) == 5``,
* ``0`` elsewhere,

a function of the features' sum that is not monotone in it, so no linear reward reproduces it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .benchmark_grid import LayoutGrid, check_grid_options, grid_mdp

__all__ = ["OFFSETS", "FEATURE_NAMES", "neighbourhoods", "binaryworld_reward", "make_binaryworld"]

#: The 3 x 3 neighbourhood's ``(dr, dc)``, in feature order.
OFFSETS = tuple((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1))
FEATURE_NAMES = tuple(f"nb_{dr:+d}{dc:+d}" for dr, dc in OFFSETS)


def neighbourhoods(blue: np.ndarray) -> np.ndarray:
    """``(S, 9)``: each cell's 3 x 3 neighbourhood of ``blue (n, n)`` (bool), outside the grid red."""
    n = blue.shape[0]
    padded = np.pad(blue.astype(np.float64), 1)
    return np.stack([padded[1 + dr:1 + dr + n, 1 + dc:1 + dc + n].reshape(-1) for dr, dc in OFFSETS], -1)


def binaryworld_reward(phi: np.ndarray) -> np.ndarray:
    """``(S,)`` the true reward from the neighbourhood colours ``phi (S, 9)``."""
    k = phi.sum(-1)
    return np.where(k == 4, 1.0, np.where(k == 5, -1.0, 0.0))


def make_binaryworld(
    size: int = 32,
    *,
    p_blue: float = 0.5,
    slip: float = 0.3,
    gamma: float = 0.9,
    layout_seed: int = 0,
    dtype: torch.dtype | None = None,
    device: Any = "cpu",
) -> LayoutGrid:
    """Build a BinaryWorld (module docstring).

    Args:
        size: the grid's side ``n`` (``S = n^2`` states).
        p_blue: probability that a cell is blue.
        slip: probability that an action is replaced by a uniformly random one.
        gamma: discount.
        layout_seed: seeds the colours.
        dtype, device: of the MDP (default float64, CPU).

    Raises:
        ValueError: naming the option, for any value outside its range.
    """
    check_grid_options(size, slip, gamma)
    if not 0.0 <= float(p_blue) <= 1.0:
        raise ValueError(f"p_blue: expected a probability in [0, 1], got {p_blue}")
    blue = np.random.default_rng(layout_seed).random((size, size)) < p_blue
    phi = neighbourhoods(blue)
    mdp = grid_mdp(size, slip, gamma, phi, dtype=dtype, device=device)
    reward = torch.as_tensor(binaryworld_reward(phi), dtype=mdp.dtype, device=mdp.device)
    return LayoutGrid(mdp=mdp, feature_names=FEATURE_NAMES, reward=reward, grid_shape=(size, size), layout_seed=int(layout_seed),
                      options=dict(size=size, p_blue=p_blue, slip=slip, gamma=gamma), layout={"blue": blue},
                      _builder=make_binaryworld)
