"""Worlds to teach in."""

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

__all__ = [
    "ACTIONS", "CELL_TYPES", "DEFAULT_LANES", "FEATURE_NAMES", "TABLE1_WEIGHTS",
    "CarWorld", "LaneSpec", "ObjectSpec", "make_car_world",
]
