"""ObjectWorld (Levine, Popovic and Koltun, NeurIPS 2011): a nonlinear IRL benchmark.

An ``n x n`` slippery grid (:mod:`~torch_aitl.envs.benchmark_grid`: 5 actions, a move replaced by
a uniformly random action with probability ``slip``, 0.3 by default) with ``num_objects``
objects on distinct random cells, each with an *inner* and an *outer* colour drawn uniformly
from ``colours`` (``C >= 2``). Let ``D_o(s, c)`` / ``D_i(s, c)`` be the Euclidean distance (in
cells) from cell ``s`` to the nearest object of outer / inner colour ``c``; a colour no object
has counts as :func:`far` (further than any two cells). The true reward is

* ``+1`` where ``D_o(s, 0) <= 3`` and ``D_o(s, 1) <= 2``,
* ``-1`` where ``D_o(s, 0) <= 3`` only,
* ``0`` elsewhere,

which no linear function of the features below reproduces (it is an AND of two thresholds).
Features (``features=``):

* ``"continuous"``: the ``2 C`` distances ``D_o(s, 0..C-1), D_i(s, 0..C-1)``;
* ``"discrete"``: their thresholded indicators ``[D(s, c) <= k]`` for ``k = 1..n``
  (``2 C n`` binary features, outer colours first, then inner, thresholds innermost).

Inner colours are distractors: the reward reads outer colours 0 and 1 only.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from .benchmark_grid import LayoutGrid, check_grid_options, grid_mdp

__all__ = ["FEATURES", "far", "object_distances", "objectworld_reward", "make_objectworld"]

FEATURES = ("continuous", "discrete")


def far(size: int) -> float:
    """The distance given to a colour no object has: one more than the grid's diagonal."""
    return math.sqrt(2.0) * size + 1.0


def object_distances(size: int, positions: np.ndarray, colours: np.ndarray, num_colours: int) -> np.ndarray:
    """``(S, C)``: from every cell, the Euclidean distance to the nearest object of each colour.

    ``positions (M, 2)`` are the objects' ``(row, col)``, ``colours (M,)`` their colours.
    """
    rows, cols = np.divmod(np.arange(size * size), size)
    cells = np.stack([rows, cols], -1).astype(np.float64)  # (S, 2)
    d = np.linalg.norm(cells[:, None, :] - positions[None].astype(np.float64), axis=-1)  # (S, M)
    out = np.full((size * size, num_colours), far(size))
    for c in range(num_colours):  # C is a handful of colours, not states
        if (colours == c).any():
            out[:, c] = d[:, colours == c].min(-1)
    return out


def objectworld_reward(outer: np.ndarray) -> np.ndarray:
    """``(S,)`` the true reward from the outer-colour distances ``outer (S, C)``."""
    near0, near1 = outer[:, 0] <= 3.0, outer[:, 1] <= 2.0
    return np.where(near0 & near1, 1.0, np.where(near0, -1.0, 0.0))


def make_objectworld(
    size: int = 32,
    *,
    colours: int = 2,
    num_objects: int = 50,
    slip: float = 0.3,
    gamma: float = 0.9,
    features: str = "continuous",
    layout_seed: int = 0,
    dtype: torch.dtype | None = None,
    device: Any = "cpu",
) -> LayoutGrid:
    """Build an ObjectWorld (module docstring).

    Args:
        size: the grid's side ``n`` (``S = n^2`` states).
        colours: ``C >= 2``, the number of colours.
        num_objects: objects placed on distinct cells, at most ``n^2``.
        slip: probability that an action is replaced by a uniformly random one.
        gamma: discount.
        features: ``"continuous"`` or ``"discrete"``.
        layout_seed: seeds the objects' cells and colours.
        dtype, device: of the MDP (default float64, CPU).

    Raises:
        ValueError: naming the option, for any value outside its range.
    """
    check_grid_options(size, slip, gamma)
    if isinstance(colours, bool) or not isinstance(colours, (int, np.integer)) or colours < 2:
        raise ValueError(f"colours: expected an integer >= 2 (the reward reads outer colours 0 and 1), got {colours!r}")
    if isinstance(num_objects, bool) or not isinstance(num_objects, (int, np.integer)) or not 0 <= num_objects <= size * size:
        raise ValueError(f"num_objects: expected an integer in [0, {size * size}] (one object per cell at most), "
                         f"got {num_objects!r}")
    if features not in FEATURES:
        raise ValueError(f"features: expected one of {FEATURES}, got {features!r}")
    rng = np.random.default_rng(layout_seed)
    cells = rng.choice(size * size, size=num_objects, replace=False)
    positions = np.stack(np.divmod(cells, size), -1)
    inner, outer = rng.integers(0, colours, num_objects), rng.integers(0, colours, num_objects)
    d_out = object_distances(size, positions, outer, colours)
    d_in = object_distances(size, positions, inner, colours)
    dist = np.concatenate([d_out, d_in], -1)  # (S, 2C)
    kinds = [f"outer{c}" for c in range(colours)] + [f"inner{c}" for c in range(colours)]
    if features == "continuous":
        phi, names = dist, tuple(f"dist_{k}" for k in kinds)
    else:
        k = np.arange(1, size + 1)
        phi = (dist[:, :, None] <= k).reshape(size * size, -1).astype(np.float64)
        names = tuple(f"{kind}<={t}" for kind in kinds for t in k)
    mdp = grid_mdp(size, slip, gamma, phi, dtype=dtype, device=device)
    reward = torch.as_tensor(objectworld_reward(d_out), dtype=mdp.dtype, device=mdp.device)
    options = dict(size=size, colours=colours, num_objects=num_objects, slip=slip, gamma=gamma, features=features)
    return LayoutGrid(mdp=mdp, feature_names=names, reward=reward, grid_shape=(size, size), layout_seed=int(layout_seed),
                       options=options, layout={"cells": positions, "inner": inner, "outer": outer},
                       _builder=make_objectworld)
