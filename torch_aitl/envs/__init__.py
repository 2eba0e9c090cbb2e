"""Worlds to teach in: the :class:`World` interface, the paper's car world and its variants, any
tabular MDP as a world (:class:`TabularWorld`), and gridworlds with cycles."""

from typing import Any

from .base import World, WorldBase
from .car_world import (
    ACTIONS,
    CELL_TYPES,
    DEFAULT_LANES,
    FEATURE_NAMES,
    TABLE1_WEIGHTS,
    CarWorld,
    LaneSpec,
    ObjectSpec,
    make_car_world,
)
from .gridworld import Gridworld, make_gridworld
from .tabular import TabularWorld
from .variants import Interaction, NonlinearCarWorld, make_nonlinear_car_world

# Registered with torch_aitl.config: env=npz, gym (tabular_config), seals, objectworld, binaryworld, random_grid.
from . import benchmark_config, random_grid, seals_config, tabular_config  # noqa: E402,F401,I001

__all__ = [
    "ACTIONS", "CELL_TYPES", "DEFAULT_LANES", "FEATURE_NAMES", "TABLE1_WEIGHTS",
    "World", "WorldBase", "CarWorld", "NonlinearCarWorld", "Interaction", "LaneSpec", "ObjectSpec",
    "make_car_world", "make_nonlinear_car_world", "make_world", "TabularWorld", "Gridworld", "make_gridworld",
]


def make_world(env: Any, *, dtype: Any = None, device: Any = "cpu") -> World:
    """The world of an ``env`` config (a :class:`~torch_aitl.config.EnvConfig`, or a mapping
    checked into one: ``{"name": "car", ...}``)."""
    import torch

    from ..config import EnvConfig, load_config

    if not isinstance(env, EnvConfig):
        env = load_config({"env": dict(env)}).env
    return env.build(dtype=torch.float64 if dtype is None else dtype, device=device)
