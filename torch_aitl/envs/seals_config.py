"""``env=seals env.id=seals/CliffWorld7x4-v0``: a seals tabular environment as a world of the command line.

The config schema of :func:`~torch_aitl.envs.seals_env.seals_world`, registered with
:func:`torch_aitl.config.register_env` when :mod:`torch_aitl.envs` is imported. Selecting it
sets what ``env=npz`` / ``env=gym`` set (:data:`~torch_aitl.envs.tabular_config.TABULAR_IMPLIED`).
The environment is made when the config is checked, so that a missing seals, an unknown id or an
environment without tables is a one-line error before anything is computed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..checks import ConfigError, fail, integer, number, opt, optional
from ..config import IMPLIED, EnvConfig, register_env
from .tabular_config import TABULAR_IMPLIED, _max_norm, _path, _tasks, check_states, features_file, made_env, required

__all__ = ["SealsEnvConfig"]


@dataclass
class SealsEnvConfig(EnvConfig):
    """A seals tabular environment (its tables, horizon and reward, the expert's); docs/coming-from-imitation.md."""

    name: str = opt("seals", required("a world name"), "a seals tabular environment")
    id: str = opt("???", required("a seals environment id, e.g. env.id=seals/CliffWorld7x4-v0"),
                  "gymnasium.make id of a seals tabular environment (mandatory)")
    gamma: float = opt(1.0, number(0, 1, what="a discount in [0, 1]"), "discount (1: imitation's default)")
    features: str | None = opt(None, optional(_path), "an (S, d) .npy of state features; null: the environment's "
                               "observation matrix, else one-hot states")
    tasks: list | None = opt(None, optional(_tasks), "start states per task; null: one task per state with P0 > 0")
    horizon: int | None = opt(None, optional(integer(1)), "steps per episode; null: the environment's")

    def build(self, *, dtype, device):
        from .seals_env import seals_world

        return seals_world(self._env(), features=self._features(), gamma=self.gamma, horizon=self.horizon,
                           tasks=self.tasks, dtype=dtype, device=device)

    def _env(self) -> Any:
        """The environment (made once, to read its tables at check time)."""
        def make() -> Any:
            from .seals_env import SEALS_HINT, make_seals

            try:
                return make_seals(self.id)
            except ImportError:
                raise ConfigError(SEALS_HINT) from None

        return made_env(self, make, accepts="a registered seals tabular environment id, e.g. seals/CliffWorld7x4-v0",
                        table="transition_matrix",
                        tabular="a seals tabular environment (one with a transition_matrix: seals/CliffWorld7x4-v0, "
                                "seals/Random-v0, seals/Branching-v0, ...)")

    def _features(self) -> np.ndarray | None:
        return features_file(self)

    def _phi(self) -> np.ndarray:
        phi = self._features()
        if phi is not None:
            return phi
        obs = getattr(self._env().unwrapped, "observation_matrix", None)
        return np.eye(self._num_states()) if obs is None else np.asarray(obs)

    def _num_states(self) -> int:
        return int(np.asarray(self._env().unwrapped.transition_matrix).shape[0])

    def check(self) -> None:
        check_states(self, self._num_states())
        unwrapped = self._env().unwrapped
        if self.horizon is None and getattr(unwrapped, "horizon", None) is None and \
                getattr(self._env().spec, "max_episode_steps", None) is None:
            fail("env.horizon", None, f"a number of steps ({self.id} has no horizon of its own)")

    def num_tasks(self) -> int:
        if self.tasks is not None:
            return len(self.tasks)
        return int((np.asarray(self._env().unwrapped.initial_state_dist) > 0).sum())

    def discount(self) -> float:
        return self.gamma

    def max_feature_norm(self) -> float:
        return _max_norm(np.asarray(self._phi(), dtype=np.float64))

    def max_reward(self, scale: float) -> float:
        return scale * float(np.abs(np.asarray(self._env().unwrapped.reward_matrix, dtype=np.float64)).max(initial=0.0))


IMPLIED[("env", "seals")] = TABULAR_IMPLIED
register_env(SealsEnvConfig)
