"""``env=npz`` and ``env=gym``: any tabular MDP as a world of the command line.

The two config schemas of :class:`~torch_aitl.envs.tabular.TabularWorld`, registered with
:func:`torch_aitl.config.register_env` when :mod:`torch_aitl.envs` is imported:

* ``env=npz env.path=M.npz``: an ``.npz`` in :mod:`torch_aitl.mdp_io`'s format plus the optional
  arrays of :data:`~torch_aitl.envs.tabular.NPZ_EXTRAS` (:meth:`TabularWorld.from_npz`);
* ``env=gym env.id=FrozenLake-v1``: a gymnasium toy-text environment (:meth:`TabularWorld.from_gymnasium`;
  gymnasium is an optional extra, and its absence is a one-line config error).

Selecting either sets ``init_tasks=[]`` (the learner starts from ``lambda_1 = 0``: the car
world's default initial skills, tasks 0-3, mean nothing on another MDP) and
``learner.radius=1000`` (:data:`TABULAR_IMPLIED`). Command-line values still win.

What can be read cheaply (the file's arrays, the environment's tables) is read when the config
is checked, so that a missing file, an unknown id, a wrong number of weights or a scale that
overflows is reported before anything is computed (:func:`torch_aitl.config.validate`).
"""

from __future__ import annotations

import math
import zipfile
import zlib
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from ..checks import ConfigError, boolean, fail, integer, number, number_list, opt, optional
from ..config import IMPLIED, EnvConfig, register_env
from .tabular import effective_horizon

__all__ = ["GYM_INSTALL_HINT", "TABULAR_IMPLIED", "NpzEnvConfig", "GymEnvConfig", "required"]

GYM_INSTALL_HINT = 'env=gym needs gymnasium, which is not installed: pip install -e ".[gym]"'
_MISSING = "???"  # Hydra's marker of a mandatory value left unset


def required(what: str):
    """A mandatory string (Hydra's ``???`` left unset fails, naming ``what`` is expected)."""

    def check(key, v):
        if not isinstance(v, str) or not v or v == _MISSING:
            fail(key, v, what)
        return v

    return check


def _path(key, v):
    if not isinstance(v, str) or not v:
        fail(key, v, "a file path, or null")
    return v


def _tasks(key, v):
    """A list of start states (one task each) or a list of groups of start states."""
    expected = "a list of start states (one task each) or of lists of start states, e.g. [[0, 1], [5]]"
    if not isinstance(v, (list, tuple)) or not v:
        fail(key, v, expected)
    out = []
    for g in v:
        group = list(g) if isinstance(g, (list, tuple)) else [g]
        if not group or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in group):
            fail(key, v, expected)
        out.append([int(s) for s in group])
    return out


def _mapping(key, v):
    if not isinstance(v, Mapping):
        fail(key, v, "a mapping of gymnasium.make keyword arguments, e.g. {is_slippery: false}")
    return dict(v)


def _check_tasks(tasks: list | None, num_states: int) -> None:
    for k, group in enumerate(tasks or []):
        for s in group:
            if s >= num_states:
                fail(f"env.tasks[{k}]", group, f"state indices in 0..{num_states - 1}")


#: The longest demonstrations a world may ask for: every teaching step samples and sums over that
#: many steps, so a longer one is a typo or a default gone wrong (gamma near 1), refused at once.
MAX_HORIZON = 100_000


def _horizon(key, v):
    if v is None:
        return None
    return integer(1, MAX_HORIZON, "steps per sampled demonstration")(key, v)


def features_file(cfg: EnvConfig) -> np.ndarray | None:
    """The ``(S, d)`` array of ``cfg.features`` (an ``.npy`` path, or ``None``), read once and checked."""
    if cfg.features is None:
        return None
    cached = cfg.__dict__.get("_phi")
    if cached is None:
        try:
            cached = np.load(cfg.features, allow_pickle=False)
        except (OSError, ValueError) as err:
            fail("env.features", cfg.features, f"a readable .npy of shape (S, d) ({type(err).__name__}: {err})")
        if not isinstance(cached, np.ndarray) or cached.ndim != 2 or not np.issubdtype(cached.dtype, np.number):
            fail("env.features", cfg.features, "a numeric .npy array of shape (S, d)")
        cfg.__dict__["_phi"] = cached
    return cached


def made_env(cfg: EnvConfig, make: Callable[[], Any], *, accepts: str, table: str, tabular: str) -> Any:
    """``cfg``'s environment, made by ``make()`` once and kept on ``cfg`` (it is read again at
    check time). An error of ``make`` (other than a :class:`ConfigError`, e.g. a missing
    package's hint) is ``env.id``'s, expecting ``accepts``; an environment without
    ``env.unwrapped.<table>`` is refused expecting ``tabular``."""
    env = cfg.__dict__.get("_made")
    if env is not None:
        return env
    try:
        env = make()
    except ConfigError:
        raise
    except Exception as err:  # gymnasium raises its own error types for unknown ids and arguments
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        fail("env.id", cfg.id, f"{accepts} ({msg})")
    if not hasattr(env.unwrapped, table):
        fail("env.id", cfg.id, tabular)
    cfg.__dict__["_made"] = env
    return env


def check_states(cfg: EnvConfig, num_states: int) -> None:
    """``env.features`` has a row per state and ``env.tasks`` names states that exist."""
    phi = features_file(cfg)
    if phi is not None and phi.shape[0] != num_states:
        fail("env.features", cfg.features, f"an (S, d) array with S = {num_states} (the states of {cfg.id})")
    _check_tasks(cfg.tasks, num_states)


def _max_norm(phi: np.ndarray) -> float:
    return float(np.linalg.norm(phi.astype(np.float64), axis=-1).max()) if phi.size else 0.0


@dataclass
class NpzEnvConfig(EnvConfig):
    """An MDP from an ``.npz`` (``torch_aitl.mdp_io.save_mdp``'s arrays plus ``true_weights``, ``true_reward``,
    ``horizon``, ``tasks``, ``feature_names``, ``grid_shape``, ``action_names``); docs/own-mdp-cli.md."""

    name: str = opt("npz", required("a world name"), "a tabular MDP from an .npz file")
    path: str = opt(_MISSING, required("the path of an .npz in torch_aitl.mdp_io's format (env.path=M.npz)"),
                    "the .npz file (mandatory)")
    true_weights: list | None = opt(None, optional(number_list),
                                    "the expert's reward weights (d,); null: the file's true_weights or true_reward")
    tasks: list | None = opt(None, optional(_tasks), "start states per task; null: the file's, else one task per "
                             "state with P0 > 0")
    horizon: int | None = opt(None, _horizon, "steps per sampled demonstration (at most 100000); null: the file's, "
                              "else the MDP's depth, else until gamma^H <= 1e-3")

    def build(self, *, dtype, device):
        from .tabular import TabularWorld

        return TabularWorld.from_npz(self.path, true_weights=self.true_weights, tasks=self.tasks,
                                     horizon=self.horizon, dtype=dtype, device=device)

    def _arrays(self) -> dict[str, np.ndarray]:
        """The file's small arrays (read once; the transitions are left to the build)."""
        cached = self.__dict__.get("_cache")
        if cached is not None:
            return cached
        unreadable = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)  # a truncated file among them
        try:
            archive = np.load(self.path, allow_pickle=False)
        except unreadable as err:
            fail("env.path", self.path, f"a readable .npz in torch_aitl.mdp_io's format ({type(err).__name__}: {err})")
        if not isinstance(archive, np.lib.npyio.NpzFile):
            fail("env.path", self.path, "an .npz archive (it holds a single .npy array)")
        with archive:
            keys = set(archive.files)
            try:
                arrays = {k: archive[k] for k in ("features", "initial", "terminal", "gamma", "true_weights",
                                                  "true_reward", "tasks", "feature_names", "horizon") if k in keys}
            except unreadable as err:
                fail("env.path", self.path, f"a readable .npz without object arrays ({type(err).__name__}: {err})")
        missing = [k for k in ("features", "initial", "gamma") if k not in keys]
        if not ({"transitions"} <= keys or {"next_states", "next_probs"} <= keys):
            missing.append("transitions (or next_states and next_probs)")
        if missing:
            fail("env.path", self.path, f"an .npz in torch_aitl.mdp_io's format (missing {', '.join(missing)})")
        if arrays["features"].ndim != 2:
            fail("env.path", self.path, f"`features` of shape (S, d), got {arrays['features'].shape}")
        phi = arrays["features"]
        if not np.issubdtype(phi.dtype, np.number) or not np.isfinite(phi).all():
            bad = "not numbers" if not np.issubdtype(phi.dtype, np.number) else \
                f"features[{', '.join(str(int(i)) for i in np.argwhere(~np.isfinite(phi))[0])}] = {phi[~np.isfinite(phi)][0]}"
            fail("env.path", self.path, f"finite real `features` ({bad})")
        g = arrays["gamma"]
        if g.ndim != 0 or not np.issubdtype(g.dtype, np.number) or not (0.0 <= float(g) <= 1.0):
            fail("env.path", self.path, f"a 0-d `gamma` in [0, 1], got {g.tolist()!r}")
        self.__dict__["_cache"] = arrays
        return arrays

    def _phi(self) -> np.ndarray:
        a = self._arrays()
        phi = a["features"].astype(np.float64)
        if "terminal" in a and a["terminal"].shape == (phi.shape[0],):
            phi = phi * ~a["terminal"].astype(bool)[:, None]  # terminal states carry no reward
        return phi

    def _weights(self) -> np.ndarray | None:
        if self.true_weights is not None:
            return np.asarray(self.true_weights, dtype=np.float64)
        w = self._arrays().get("true_weights")
        return None if w is None else w.astype(np.float64)

    def check(self, *, expert: bool = True) -> None:
        """The file's arrays; with ``expert`` (teaching, not fitting) also that the expert's reward is known."""
        a = self._arrays()
        S, d = a["features"].shape
        if self.true_weights is not None and len(self.true_weights) != d:
            fail("env.true_weights", self.true_weights, f"{d} numbers (one per feature of {self.path})")
        if expert and self.true_weights is None and "true_weights" not in a and "true_reward" not in a:
            fail("env.true_weights", None, f"{d} numbers: {self.path} has neither `true_weights` nor `true_reward`, "
                  "so the expert's reward must be given (env.true_weights=[...])")
        _check_tasks(self.tasks, S)
        if self.horizon is None and "horizon" not in a and not a.get("terminal", np.zeros(0)).any():
            gamma = float(a["gamma"])  # no terminal states: the default horizon runs until gamma^H <= 1e-3
            default = math.inf if gamma >= 1.0 else effective_horizon(gamma)
            if default > MAX_HORIZON:
                took = "no end (gamma = 1)" if math.isinf(default) else f"{default} steps (until gamma^H <= 1e-3)"
                fail("env.horizon", None, f"the steps per demonstration: {self.path} has gamma = {gamma:g}, no terminal "
                     f"states and no `horizon`, so the default would be {took}; set env.horizon=<steps> (at most "
                     f"{MAX_HORIZON})")

    def num_tasks(self) -> int:
        if self.tasks is not None:
            return len(self.tasks)
        a = self._arrays()
        t = a.get("tasks")
        if t is not None:
            return int(t.shape[0]) if t.ndim else 1
        return int((a["initial"] > 0).sum())

    def feature_names(self) -> tuple[str, ...]:
        names = self._arrays().get("feature_names")
        if names is not None and names.ndim == 1:
            return tuple(str(n) for n in names.tolist())
        return tuple(f"f{k}" for k in range(self._arrays()["features"].shape[1]))

    def discount(self) -> float:
        return float(self._arrays()["gamma"])

    def max_feature_norm(self) -> float:
        return _max_norm(self._phi())

    def max_reward(self, scale: float) -> float | None:
        w = self._weights()
        if w is not None and w.shape == (self._phi().shape[1],):
            return scale * float(np.abs(self._phi() @ w).max(initial=0.0))
        r = self._arrays().get("true_reward")
        if r is not None and np.issubdtype(r.dtype, np.number):
            return scale * float(np.abs(r).max(initial=0.0))
        return None


@dataclass
class GymEnvConfig(EnvConfig):
    """A gymnasium toy-text environment (FrozenLake, CliffWalking, Taxi); the expert's reward is its
    own, ``E[R | s, a]``; docs/own-mdp-cli.md."""

    name: str = opt("gym", required("a world name"), "a gymnasium toy-text environment")
    id: str = opt(_MISSING, required("a gymnasium environment id, e.g. env.id=FrozenLake-v1"),
                  "gymnasium.make id (mandatory)")
    gamma: float = opt(0.99, number(0, 1, hi_open=True, what="a discount in [0, 1)"), "discount")
    features: str | None = opt(None, optional(_path), "an (S, d) .npy of state features; null: one-hot states")
    tasks: list | None = opt(None, optional(_tasks), "start states per task; null: one task per reset state")
    horizon: int | None = opt(None, _horizon, "steps per sampled demonstration (at most 100000); null: the time limit")
    done_state: bool | None = opt(None, optional(boolean),
                                  "add an absorbing state for episode ends (null: when the environment needs one)")
    make_kwargs: dict | None = opt(None, optional(_mapping),
                                   "gymnasium.make arguments, e.g. {map_name: 8x8, is_slippery: false}; null: none")

    def build(self, *, dtype, device):
        from .tabular import TabularWorld

        return TabularWorld.from_gymnasium(self.id, features=self._features(), tasks=self.tasks, gamma=self.gamma,
                                           horizon=self.horizon, done_state=self.done_state, dtype=dtype,
                                           device=device, **(self.make_kwargs or {}))

    def _env(self) -> Any:
        """The environment (made once, to read its tables at check time)."""
        def make() -> Any:
            try:
                import gymnasium
            except ImportError:
                raise ConfigError(GYM_INSTALL_HINT) from None
            return gymnasium.make(self.id, **(self.make_kwargs or {}))

        return made_env(self, make, accepts=f"an id gymnasium.make accepts with env.make_kwargs={self.make_kwargs or {}}",
                        table="P", tabular="a toy-text environment with a transition table env.unwrapped.P "
                                           "(FrozenLake-v1, CliffWalking-v1, Taxi-v3, ...)")

    def _features(self) -> np.ndarray | None:
        return features_file(self)

    def _num_states(self) -> int:
        return len(self._env().unwrapped.P)

    def check(self) -> None:
        check_states(self, self._num_states())

    def num_tasks(self) -> int | None:
        if self.tasks is not None:
            return len(self.tasks)
        p0 = getattr(self._env().unwrapped, "initial_state_distrib", None)
        return None if p0 is None else int((np.asarray(p0) > 0).sum())

    def discount(self) -> float:
        return self.gamma

    def max_feature_norm(self) -> float:
        phi = self._features()
        return 1.0 if phi is None else _max_norm(phi)

    def max_reward(self, scale: float) -> float:
        P = self._env().unwrapped.P
        return scale * max((abs(float(r)) for acts in P.values() for outs in acts.values() for _, _, r, _ in outs),
                           default=0.0)


#: What selecting ``env=npz`` or ``env=gym`` sets elsewhere (a command-line value still wins): no
#: initial skills, and an Omega wide enough for the targets of one-hot features (one weight per
#: state, so ``||lambda*||`` grows with the number of states; CliffWalking's is about 61).
TABULAR_IMPLIED = {"init_tasks": [], "learner": {"radius": 1000.0}}

for _schema in (NpzEnvConfig, GymEnvConfig):
    IMPLIED[("env", _schema().name)] = TABULAR_IMPLIED
    register_env(_schema)
