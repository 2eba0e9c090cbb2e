"""``env=objectworld`` and ``env=binaryworld``: the field's nonlinear IRL benchmarks as config options.

Registered with :func:`torch_aitl.config.register_env` when :mod:`torch_aitl.config` is imported
(docs/irl-benchmarks.md). ``env.layout_seed`` draws the layout (objects, or cell colours),
separately from the run seed that draws demonstrations, so transfer worlds are the same config
with another ``layout_seed``. Selecting either sets ``init_tasks=[]`` (no initial skills: the
car world's tasks 0-3 mean nothing here), ``learner.radius=1000`` and ``metrics.evd=true`` (the
teaching runs log the benchmark's metric; :data:`BENCHMARK_IMPLIED`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..checks import fail, integer, number, one_of, opt, string
from ..config import IMPLIED, EnvConfig, register_env

__all__ = ["BENCHMARK_IMPLIED", "ObjectWorldEnvConfig", "BinaryWorldEnvConfig"]

_GAMMA = number(0, 1, hi_open=True, what="a discount in [0, 1)")
_PROB = number(0, 1, what="a probability in [0, 1]")


@dataclass
class ObjectWorldEnvConfig(EnvConfig):
    """ObjectWorld (Levine et al. 2011; :func:`torch_aitl.envs.objectworld.make_objectworld`)."""

    name: str = opt("objectworld", string, "ObjectWorld, the nonlinear IRL benchmark")
    size: int = opt(32, integer(1), "grid side n (n^2 states)")
    colours: int = opt(2, integer(2, what="an integer >= 2"), "number of colours C")
    num_objects: int = opt(50, integer(0), "objects on distinct cells")
    slip: float = opt(0.3, _PROB, "probability an action is replaced by a uniform one")
    gamma: float = opt(0.9, _GAMMA, "discount")
    features: str = opt("continuous", one_of(("continuous", "discrete")),
                        "continuous: distances to the nearest object of each colour; discrete: their indicators")
    layout_seed: int = opt(0, integer(0), "the seeded draw of the objects")

    def build(self, *, dtype, device):
        from .objectworld import make_objectworld

        return make_objectworld(self.size, colours=self.colours, num_objects=self.num_objects, slip=self.slip,
                                gamma=self.gamma, features=self.features, layout_seed=self.layout_seed, dtype=dtype,
                                device=device)

    def check(self) -> None:
        if self.num_objects > self.size * self.size:
            fail("env.num_objects", self.num_objects, f"at most size^2 = {self.size ** 2} (one object per cell)")

    def num_tasks(self) -> int:
        return self.size * self.size

    def discount(self) -> float:
        return self.gamma

    def max_feature_norm(self) -> float:
        from .objectworld import far

        d = 2 * self.colours
        return math.sqrt(d) * far(self.size) if self.features == "continuous" else math.sqrt(d * self.size)

    def max_reward(self, scale: float) -> float:
        return scale


@dataclass
class BinaryWorldEnvConfig(EnvConfig):
    """BinaryWorld (Wulfmeier et al. 2015; :func:`torch_aitl.envs.binaryworld.make_binaryworld`)."""

    name: str = opt("binaryworld", string, "BinaryWorld, the nonlinear IRL benchmark")
    size: int = opt(32, integer(1), "grid side n (n^2 states)")
    p_blue: float = opt(0.5, _PROB, "probability a cell is blue")
    slip: float = opt(0.3, _PROB, "probability an action is replaced by a uniform one")
    gamma: float = opt(0.9, _GAMMA, "discount")
    layout_seed: int = opt(0, integer(0), "the seeded draw of the colours")

    def build(self, *, dtype, device):
        from .binaryworld import make_binaryworld

        return make_binaryworld(self.size, p_blue=self.p_blue, slip=self.slip, gamma=self.gamma,
                                layout_seed=self.layout_seed, dtype=dtype, device=device)

    def num_tasks(self) -> int:
        return self.size * self.size

    def feature_names(self) -> tuple[str, ...]:
        from .binaryworld import FEATURE_NAMES

        return FEATURE_NAMES

    def discount(self) -> float:
        return self.gamma

    def max_feature_norm(self) -> float:
        return 3.0

    def max_reward(self, scale: float) -> float:
        return scale


#: What selecting ``env=objectworld`` or ``env=binaryworld`` sets elsewhere (a command-line value still wins).
BENCHMARK_IMPLIED = {"init_tasks": [], "learner": {"radius": 1000.0}, "metrics": {"evd": True}}

for _schema in (ObjectWorldEnvConfig, BinaryWorldEnvConfig):
    IMPLIED[("env", _schema().name)] = BENCHMARK_IMPLIED
    register_env(_schema)
