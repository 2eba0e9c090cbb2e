"""The car world as a ``gymnasium.Env`` (optional extra: ``pip install -e ".[gym]"`` from a clone).

gymnasium is imported only when an environment is built (:func:`make_car_env`, or the first use
of :data:`CarWorldEnv`), and nothing is registered with ``gymnasium.register`` at import time.

One step from state ``s`` with action ``a``: the reward is the world's true reward ``r(s)`` (the
state the car leaves, as the paper's ``V^xi = sum_tau gamma^tau R(s_tau)``), the next state is
drawn from ``T(. | s, a)`` and the episode terminates on reaching the terminal state: exactly
``rows`` (10) steps from any start cell. The environment's ``P`` is the gymnasium toy-text table
of the same dynamics, so :func:`torch_aitl.mdp_io.mdp_from_gymnasium` turns it back into the MDP.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from .car_world import ACTIONS, COLUMNS, CarWorld, make_car_world

__all__ = ["CarWorldEnv", "make_car_env"]

_INSTALL_HINT = ('the gymnasium environment needs gymnasium: pip install -e ".[gym]" in a clone of torch-aitl '
                 "(or pip install gymnasium)")


def _gymnasium():
    try:
        import gymnasium
    except ImportError as err:
        raise ImportError(_INSTALL_HINT) from err
    return gymnasium


@functools.cache
def _env_class():
    gym = _gymnasium()
    from gymnasium import spaces

    class CarWorldEnv(gym.Env):
        """The car world as a gymnasium environment.

        Args:
            world: a :class:`~torch_aitl.envs.car_world.CarWorld` (default: ``make_car_world(**car_world_kwargs)``).
            observation: ``"state"`` (``Discrete(S)`` state index) or ``"features"`` (the state's
                feature vector ``phi(s)``, a float32 ``Box(d,)``).
            render_mode: ``None`` or ``"ansi"`` (``render()`` returns ``world.render()`` and the
                car's position as text).
            **car_world_kwargs: passed to :func:`make_car_world` when ``world`` is not given.

        Attributes:
            world: the car world; ``state``: the current state index.
        """

        metadata = {"render_modes": ["ansi"], "render_fps": 4}

        def __init__(
            self, world: CarWorld | None = None, *, observation: str = "state", render_mode: str | None = None,
            **car_world_kwargs: Any,
        ) -> None:
            if world is not None and car_world_kwargs:
                raise ValueError(f"give either world or make_car_world arguments, not both (got {sorted(car_world_kwargs)})")
            if observation not in ("state", "features"):
                raise ValueError(f"observation: expected 'state' or 'features', got {observation!r}")
            if render_mode not in (None, *self.metadata["render_modes"]):
                raise ValueError(f"render_mode: expected None or 'ansi', got {render_mode!r}")
            self.world = make_car_world(**car_world_kwargs) if world is None else world
            mdp = self.world.mdp
            self.observation = observation
            self.render_mode = render_mode
            # Successors (S, A, K) and their probabilities: never the (S, A, S) tensor of a big world.
            if mdp.is_sparse:
                self._next = mdp.next_states.cpu().numpy()
                self._probs = mdp.next_probs.detach().cpu().double().numpy()
            else:
                self._next = np.broadcast_to(np.arange(mdp.num_states), mdp.transitions.shape)
                self._probs = mdp.transitions.detach().cpu().double().numpy()
            self._initial = mdp.initial.detach().cpu().double().numpy()
            self._terminal = mdp.terminal.cpu().numpy()
            self._reward = self.world.reward().detach().cpu().double().numpy()  # (S,)
            self._features = mdp.features.detach().cpu().numpy().astype(np.float32)
            self.action_space = spaces.Discrete(mdp.num_actions)
            if observation == "state":
                self.observation_space = spaces.Discrete(mdp.num_states)
            else:
                self.observation_space = spaces.Box(
                    self._features.min(0), self._features.max(0), shape=(mdp.num_features,), dtype=np.float32
                )
            self.state: int | None = None
            self._steps = 0

        def _obs(self):
            return self.state if self.observation == "state" else self._features[self.state].copy()

        def _info(self) -> dict[str, Any]:
            return {"state": self.state, "task": self.world.task_of(self.state), "steps": self._steps}

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
            """Start from a state drawn from ``P0``, or from ``options["start_state"]``."""
            super().reset(seed=seed)
            start = (options or {}).get("start_state")
            if start is None:
                start = self.np_random.choice(len(self._initial), p=self._initial / self._initial.sum())
            elif not 0 <= int(start) < len(self._initial):
                raise ValueError(f"options['start_state']: expected a state in [0, {len(self._initial)}), got {start}")
            self.state, self._steps = int(start), 0
            return self._obs(), self._info()

        def step(self, action):
            if self.state is None:
                raise RuntimeError("step() before reset(): call reset() first")
            if self._terminal[self.state]:
                raise RuntimeError("step() after the episode terminated: call reset()")
            if not self.action_space.contains(action):
                raise ValueError(f"action: expected an integer in [0, {self.action_space.n}) ({', '.join(ACTIONS)}), got {action!r}")
            reward = float(self._reward[self.state])
            probs = self._probs[self.state, int(action)]
            k = self.np_random.choice(len(probs), p=probs / probs.sum())
            self.state = int(self._next[self.state, int(action), k])
            self._steps += 1
            return self._obs(), reward, bool(self._terminal[self.state]), False, self._info()

        def render(self):
            if self.render_mode is None:
                return None
            text = self.world.render()
            if self.state is None:
                return text + "\n(not reset)"
            if self._terminal[self.state]:
                return text + f"\nstep {self._steps}: terminal state {self.state}"
            lane, rest = divmod(self.state, 2 * self.world.rows)
            row, col = divmod(rest, 2)
            return text + (
                f"\nstep {self._steps}: state {self.state} = task T{self.world.task_of(self.state)} "
                f"lane {lane} row {row} column {COLUMNS[col]}"
            )

        @functools.cached_property
        def P(self) -> dict[int, dict[int, list[tuple[float, int, float, bool]]]]:
            """The toy-text table ``P[s][a] = [(prob, next_state, reward, terminated), ...]``."""
            table: dict[int, dict[int, list[tuple[float, int, float, bool]]]] = {}
            for s in range(self._next.shape[0]):
                r = 0.0 if self._terminal[s] else float(self._reward[s])
                table[s] = {
                    a: [(float(p), int(n), r, bool(self._terminal[n])) for n, p in zip(nxt, probs) if p > 0]
                    for a, (nxt, probs) in enumerate(zip(self._next[s], self._probs[s]))
                }
            return table

        @property
        def initial_state_distrib(self) -> np.ndarray:
            """``(S,)`` ``P0``, under the attribute name of gymnasium's toy-text environments."""
            return self._initial.copy()

    return CarWorldEnv


def make_car_env(*, observation: str = "state", render_mode: str | None = None, world: CarWorld | None = None, **car_world_kwargs: Any):
    """A fresh car-world ``gymnasium.Env``; ``car_world_kwargs`` go to :func:`make_car_world`.

    Raises:
        ImportError: if gymnasium is not installed (``pip install -e ".[gym]"``).
    """
    return _env_class()(world, observation=observation, render_mode=render_mode, **car_world_kwargs)


def __getattr__(name: str):
    # `CarWorldEnv` subclasses gymnasium.Env, so it is only built (importing gymnasium) when asked for.
    if name == "CarWorldEnv":
        return _env_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
