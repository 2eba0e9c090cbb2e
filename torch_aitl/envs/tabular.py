"""A world for any tabular MDP: an ``.npz`` file, a gymnasium toy-text environment, or a built MDP.

:class:`TabularWorld` gives an MDP what the teaching and fitting code ask of a world (the car
world's interface, without its lanes):

* ``mdp``, ``feature_names`` (``d`` names), ``grid_shape`` (``(rows, cols)`` or ``None``);
* tasks: a task is a group of start states. By default every state in the support of the start
  distribution ``P0`` is its own task; ``tasks=[[s, ...], ...]`` (or ``[s, ...]``, one state per
  task) names them, and demonstrations then start only there: ``P0`` becomes its restriction to
  the tasks' states (renormalised) when it gives each of them mass, else uniform over them.
  ``task_starts`` lists the start states of some tasks, ``task_of`` maps a state back to its task;
* the expert's reward. ``true_weights (d,)`` when it is linear in the features, else ``None``.
  :meth:`TabularWorld.true_reward` returns it in its own shape: ``(S,)`` for a state reward,
  ``(S, A)`` for a state-action reward (``state_action`` says which; gymnasium environments pay
  rewards on transitions, so theirs is ``r(s, a) = E[R | s, a]``). :meth:`TabularWorld.true_reward_sa`
  is always ``(S, A)``, so a consumer can plan for either with ``state_action=True``.

When the expert's reward is state-action but the learner's reward is linear in state features,
no ``lambda`` reproduces the expert exactly: the teaching target ``lambda*`` is then the best
linear explanation, the batch MCE-IRL fit to the expert's feature expectations over ``P0``
(as for the car world's nonlinear variant).

``horizon`` is how many steps a sampled demonstration may take: the file's or the caller's, else
the environment's time limit, else the MDP's depth when every trajectory ends, else the number of
steps after which discounting leaves less than :data:`HORIZON_TAIL` of the total weight.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..mdp_io import load_mdp, mdp_from_gymnasium
from ..mdp import TabularMDP, Tensor

__all__ = ["HORIZON_TAIL", "NPZ_EXTRAS", "TabularWorld", "effective_horizon"]

#: Discount weight ``gamma^H`` that a default horizon may leave out (see :func:`effective_horizon`).
HORIZON_TAIL = 1e-3

#: Optional arrays a world's ``.npz`` may carry besides those of :func:`torch_aitl.mdp_io.save_mdp`.
NPZ_EXTRAS = {
    "true_weights": "(d,) float: the expert's reward weights, reward <w, phi(s)>",
    "true_reward": "(S,) or (S, A) float: the expert's reward itself (instead of true_weights)",
    "horizon": "0-d int: steps per sampled demonstration",
    "tasks": "(K,) or (K, m) int: each task's start states (rows padded with -1)",
    "feature_names": "(d,) str",
    "grid_shape": "(2,) int: (rows, cols); state r * cols + c is the cell (r, c)",
    "action_names": "(A,) str: one label per action, shown by render()",
}

# Greedy-action arrows of the gymnasium grids (their action numbering).
_GYM_ARROWS = {"FrozenLakeEnv": ("<", "v", ">", "^"), "CliffWalkingEnv": ("^", ">", "v", "<")}


def effective_horizon(gamma: float, tail: float = HORIZON_TAIL) -> int:
    """Smallest ``H`` with ``gamma^H <= tail``: demonstrations of ``H`` steps miss at most that share."""
    if gamma <= 0.0:
        return 1
    return max(1, int(math.ceil(math.log(tail) / math.log(gamma))))


def _default_horizon(mdp: TabularMDP) -> int:
    depth = mdp.depth
    return depth if depth is not None and depth > 0 else effective_horizon(mdp.gamma)


def _parse_tasks(tasks: Any, mdp: TabularMDP) -> tuple[tuple[int, ...], ...]:
    """Task groups as tuples of state indices (default: one task per state with ``P0 > 0``)."""
    S = mdp.num_states
    if tasks is None:
        return tuple((int(s),) for s in torch.nonzero(mdp.initial > 0).squeeze(-1).tolist())
    if isinstance(tasks, (Tensor, np.ndarray)):
        tasks = np.asarray(tasks.cpu() if isinstance(tasks, Tensor) else tasks).tolist()
    if not isinstance(tasks, Sequence) or isinstance(tasks, (str, bytes)) or len(tasks) == 0:
        raise ValueError(f"tasks: expected a non-empty list of start states or of groups of start states, got {tasks!r}")
    out = []
    for k, group in enumerate(tasks):
        members = [group] if not isinstance(group, Sequence) or isinstance(group, (str, bytes)) else list(group)
        states = []
        for s in members:
            if isinstance(s, (bool, float)) or not isinstance(s, (int, np.integer)):
                raise ValueError(f"tasks[{k}]: expected integer state indices, got {s!r}")
            if int(s) == -1:  # padding of a rectangular (K, m) array
                continue
            if not 0 <= int(s) < S:
                raise ValueError(f"tasks[{k}]: state {s} outside [0, {S})")
            if bool(mdp.terminal[int(s)]):
                raise ValueError(f"tasks[{k}]: state {s} is terminal, so no demonstration can start there")
            states.append(int(s))
        if not states:
            raise ValueError(f"tasks[{k}]: no start state")
        out.append(tuple(states))
    return tuple(out)


def _task_start_distribution(p0: Tensor, members: Tensor) -> Tensor:
    """``(S,)``: the start distribution when tasks are given: ``P0`` restricted to the tasks'
    start states ``members (S,) bool`` and renormalised when it gives every one of them mass,
    else uniform over them (a gymnasium environment's reset states rarely include the states a
    user wants to teach from)."""
    if bool((p0[members] > 0).all()):
        restricted = p0 * members
        return restricted / restricted.sum()
    return members.to(p0.dtype) / members.sum()


@dataclass
class TabularWorld:
    """A tabular MDP as a world to teach in or fit a reward on.

    Build it with :meth:`from_npz`, :meth:`from_gymnasium` or :meth:`from_mdp`.

    Attributes:
        mdp: the :class:`~torch_aitl.mdp.TabularMDP`.
        feature_names: ``d`` names of the features.
        tasks: ``K`` groups of start states (tuples of state indices).
        true_weights: ``(d,)`` the expert's reward weights when that reward is linear in the
            features, else ``None``.
        horizon: steps per sampled demonstration (see the module docstring).
        grid_shape: ``(rows, cols)`` when states ``0 .. rows*cols - 1`` are the cells of a grid
            (row-major), else ``None``; further states (an added terminal state) are not drawn.
        action_names: one short label per action (the arrows of :meth:`render`).
        cell_labels: one character per grid cell (e.g. FrozenLake's ``S F H G``), or ``None``.
        name: where the world came from (for summaries).
    """

    mdp: TabularMDP
    feature_names: tuple[str, ...]
    tasks: tuple[tuple[int, ...], ...]
    true_weights: Tensor | None
    horizon: int
    grid_shape: tuple[int, int] | None = None
    action_names: tuple[str, ...] | None = None
    cell_labels: tuple[str, ...] | None = None
    name: str = "tabular"
    _reward: Tensor | None = None  # the expert's reward table when not given by true_weights

    def __post_init__(self) -> None:
        mdp = self.mdp
        S, A, d = mdp.num_states, mdp.num_actions, mdp.num_features
        if len(self.feature_names) != d:
            raise ValueError(f"feature_names: expected {d} names (one per feature), got {len(self.feature_names)}")
        if self.true_weights is not None:
            w = torch.as_tensor(self.true_weights, device=mdp.device)
            if w.shape != (d,):
                raise ValueError(f"true_weights: expected shape ({d},) for the MDP's d = {d} features, got {tuple(w.shape)}")
            if not torch.isfinite(w).all():
                raise ValueError("true_weights: contains NaN or inf")
            self.true_weights = w.to(dtype=mdp.dtype, device=mdp.device)
            if self._reward is not None:
                raise ValueError("give the expert's reward as true_weights or as a reward table, not both")
        if self._reward is not None:
            r = torch.as_tensor(self._reward, device=mdp.device)
            if r.shape not in ((S,), (S, A)):
                raise ValueError(f"true_reward: expected shape ({S},) or ({S}, {A}), got {tuple(r.shape)}")
            if not r.is_floating_point() or not torch.isfinite(r).all():
                raise ValueError("true_reward: expected finite real numbers")
            self._reward = r.to(dtype=mdp.dtype, device=mdp.device)
        if isinstance(self.horizon, bool) or int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"horizon: expected a positive number of steps, got {self.horizon!r}")
        self.horizon = int(self.horizon)
        if self.grid_shape is not None:
            rows, cols = (int(x) for x in self.grid_shape)
            if rows < 1 or cols < 1 or rows * cols > S:
                raise ValueError(f"grid_shape: expected (rows, cols) with rows * cols <= S = {S}, got {tuple(self.grid_shape)}")
            self.grid_shape = (rows, cols)
        if self.action_names is not None and len(self.action_names) != A:
            raise ValueError(f"action_names: expected {A} names (one per action), got {len(self.action_names)}")
        given = self.tasks is not None
        self.tasks = _parse_tasks(self.tasks, mdp)
        index = torch.full((S,), -1, dtype=torch.long, device=mdp.device)
        for k, group in enumerate(self.tasks):
            for s in group:
                if index[s] >= 0:
                    raise ValueError(f"tasks: state {s} is in task {int(index[s])} and task {k}; tasks must not overlap")
                index[s] = k
        self._task_index = index
        if given:
            self.mdp = mdp.with_initial(_task_start_distribution(mdp.initial, index >= 0))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_mdp(cls, mdp: TabularMDP, *, true_weights: Any = None, true_reward: Any = None, tasks: Any = None,
                 horizon: int | None = None, feature_names: Sequence[str] | None = None,
                 grid_shape: tuple[int, int] | None = None, action_names: Sequence[str] | None = None,
                 cell_labels: Sequence[str] | None = None, name: str = "tabular") -> "TabularWorld":
        """A world for ``mdp``; the expert's reward is ``true_weights (d,)`` or ``true_reward (S,) / (S, A)``."""
        names = tuple(f"f{k}" for k in range(mdp.num_features)) if feature_names is None else tuple(str(n) for n in feature_names)
        def table(x):
            return None if x is None else torch.as_tensor(np.asarray(x.cpu() if isinstance(x, Tensor) else x), device=mdp.device)

        return cls(mdp, names, tasks, table(true_weights),
                   _default_horizon(mdp) if horizon is None else horizon, grid_shape,
                   None if action_names is None else tuple(str(a) for a in action_names),
                   None if cell_labels is None else tuple(str(c) for c in cell_labels), name,
                   table(true_reward))

    @classmethod
    def from_npz(cls, path: str | os.PathLike, *, true_weights: Any = None, tasks: Any = None,
                 horizon: int | None = None, dtype: torch.dtype | None = torch.float64, device: Any = None) -> "TabularWorld":
        """Read a world from an ``.npz``: the arrays of :func:`torch_aitl.mdp_io.save_mdp` plus :data:`NPZ_EXTRAS`.

        ``true_weights``, ``tasks`` and ``horizon`` given here override the file's. ``dtype``:
        float64 by default (IRL fits need its precision); ``None`` keeps the stored features' dtype.

        Raises:
            ValueError: naming the array and what was expected, for anything :func:`~torch_aitl.mdp_io.load_mdp`
                rejects and for a malformed optional array.
        """
        try:
            archive = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: cannot read a pickle-free .npz archive ({err})") from err
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: holds a single .npy array, expected an .npz archive")
        with archive:
            try:
                arrays = {k: archive[k] for k in archive.files}
            except ValueError as err:
                raise ValueError(f"{path}: an array is an object array, which is refused (no pickle) ({err})") from err
        extras = {k: arrays.pop(k) for k in list(arrays) if k in NPZ_EXTRAS}
        # The MDP's own arrays go through load_mdp, so its validation and messages are the one source.
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        buf.seek(0)
        try:
            mdp = load_mdp(buf, dtype=dtype, device=device)
        except ValueError as err:
            raise ValueError(str(err).replace(str(buf), str(path))) from None

        def extra(key: str, ndim: tuple[int, ...], kinds: str):
            if key not in extras:
                return None
            arr = extras[key]
            if arr.ndim not in ndim or arr.dtype.kind not in kinds:
                raise ValueError(f"{path}: `{key}` has shape {arr.shape} and dtype {arr.dtype}; expected {NPZ_EXTRAS[key]}")
            return arr

        w = extra("true_weights", (1,), "fiu")
        if w is not None and w.shape != (mdp.num_features,):
            raise ValueError(f"{path}: `true_weights` has shape {w.shape}, expected ({mdp.num_features},) (one weight per feature)")
        r = extra("true_reward", (1, 2), "fiu")
        if true_weights is not None:
            w, r = true_weights, None  # the caller's weights replace whatever expert the file names
        if w is not None and r is not None:
            raise ValueError(f"{path}: has both `true_weights` and `true_reward`; keep one (the expert's reward)")
        h = extra("horizon", (0,), "iu")
        t = extra("tasks", (1, 2), "iu")
        names = extra("feature_names", (1,), "U")
        grid = extra("grid_shape", (1,), "iu")
        if grid is not None and grid.shape != (2,):
            raise ValueError(f"{path}: `grid_shape` has shape {grid.shape}; expected {NPZ_EXTRAS['grid_shape']}")
        actions = extra("action_names", (1,), "U")
        try:
            return cls.from_mdp(
                mdp, true_weights=w, true_reward=r, tasks=tasks if tasks is not None else t,
                horizon=horizon if horizon is not None else (None if h is None else int(h)),
                feature_names=None if names is None else names.tolist(),
                grid_shape=None if grid is None else tuple(int(x) for x in grid),
                action_names=None if actions is None else actions.tolist(), name=os.fspath(path),
            )
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None

    @classmethod
    def from_gymnasium(cls, env_or_id: Any, *, features: Any = None, feature_names: Sequence[str] | None = None,
                       tasks: Any = None, gamma: float = 0.99, horizon: int | None = None,
                       done_state: bool | None = None, dtype: torch.dtype = torch.float64, device: Any = None,
                       **make_kwargs: Any) -> "TabularWorld":
        """A world from a gymnasium toy-text environment (FrozenLake, CliffWalking, Taxi) or its id.

        The MDP comes from :func:`torch_aitl.mdp_io.mdp_from_gymnasium` on ``env.unwrapped``, with
        one-hot state features unless ``features (S, d)`` are given; the expert's reward is the
        environment's expected reward ``r(s, a) = E[R | s, a]`` (a state reward ``(S,)`` if it
        does not depend on the action, with ``true_weights`` when that is linear in the features).

        Args:
            env_or_id: an environment, or an id for ``gymnasium.make(id, **make_kwargs)``.
            done_state: route ``terminated`` transitions to one added absorbing state (needed
                by CliffWalking and Taxi, whose episodes end on entering states that are not
                absorbing); default: only when needed.
            horizon: default the environment's time limit, else as the module docstring says.
        """
        if isinstance(env_or_id, str):
            try:
                import gymnasium
            except ImportError as err:
                raise ImportError('from_gymnasium needs gymnasium: pip install "torch-aitl[gym]"') from err
            env = gymnasium.make(env_or_id, **make_kwargs)
        elif make_kwargs:
            raise TypeError(f"gymnasium.make arguments {sorted(make_kwargs)} given with an environment, not an id")
        else:
            env = env_or_id
        spec = getattr(env, "spec", None)
        limit = getattr(spec, "max_episode_steps", None)
        base = env.unwrapped  # past TimeLimit and other wrappers, to the toy-text tables
        kw = dict(features=features, gamma=gamma, dtype=dtype, device=device)
        if done_state is None:
            try:
                built = mdp_from_gymnasium(base, done_state=False, **kw)
            except ValueError:
                built = mdp_from_gymnasium(base, done_state=True, **kw)
                done_state = True
        else:
            built = mdp_from_gymnasium(base, done_state=done_state, **kw)
        mdp, reward = built
        S_env = mdp.num_states - (1 if done_state else 0)
        grid = None
        labels = None
        desc = getattr(base, "desc", None)
        if desc is not None:
            desc = np.asarray(desc)
            if desc.ndim == 2 and desc.size == S_env:
                grid = (int(desc.shape[0]), int(desc.shape[1]))
                labels = tuple(c.decode() if isinstance(c, bytes) else str(c) for c in desc.reshape(-1))
        shape = getattr(base, "shape", None)
        if grid is None and shape is not None and len(shape) == 2 and int(np.prod(shape)) == S_env:
            grid = (int(shape[0]), int(shape[1]))
            cliff = getattr(base, "_cliff", None)  # CliffWalking's cliff cells, drawn as C
            if cliff is not None and np.asarray(cliff).size == S_env:
                marks = np.where(np.asarray(cliff).reshape(-1), "C", ".")
                marks[getattr(base, "start_state_index", 0)] = "S"
                marks[-1] = "G"
                labels = tuple(marks.tolist())
        if feature_names is None:
            if features is not None:
                feature_names = [f"f{k}" for k in range(mdp.num_features)]
            elif grid is not None:
                feature_names = [f"cell_{s // grid[1]}_{s % grid[1]}" for s in range(S_env)]
            else:
                feature_names = [f"state_{s}" for s in range(S_env)]
        # The expert's reward in the simplest form that is exact.
        spread = reward.amax(-1) - reward.amin(-1)
        true_weights, true_reward = None, reward
        if bool((spread <= 1e-12 * reward.abs().amax().clamp_min(1.0)).all()):
            true_reward = reward[:, 0]
            phi = mdp.features_masked
            w = torch.linalg.lstsq(phi, true_reward.unsqueeze(-1)).solution.squeeze(-1)
            if torch.allclose(phi @ w, true_reward, rtol=1e-9, atol=1e-9):
                true_weights, true_reward = w, None
        if horizon is None and limit is not None:
            horizon = int(limit)
        name = getattr(spec, "id", None) or type(base).__name__
        return cls.from_mdp(mdp, true_weights=true_weights, true_reward=true_reward, tasks=tasks, horizon=horizon,
                            feature_names=feature_names, grid_shape=grid, action_names=_GYM_ARROWS.get(type(base).__name__),
                            cell_labels=labels, name=name)

    # ------------------------------------------------------------------------ tasks
    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    @property
    def start_states(self) -> Tensor:
        """``(n,)`` long: the start states of every task, task by task."""
        return self.task_starts(range(self.num_tasks))

    @property
    def default_init_tasks(self) -> tuple[int, ...]:
        """Tasks a learner is pre-trained on by default: none (``lambda_1 = 0``)."""
        return ()

    def default_probes(self) -> tuple[tuple[int, ...], dict[str, int]]:
        """``(mu_tasks, feature_gaps)`` the metrics follow by default: the first (up to) 8 tasks, and the
        gap of every feature on task 0 when there are at most 8 features (a one-hot world has one
        feature per state: name the ones you want with ``metrics.feature_gaps``)."""
        gaps = {f: 0 for f in self.feature_names} if len(self.feature_names) <= 8 else {}
        return tuple(range(min(self.num_tasks, 8))), gaps

    def task_starts(self, tasks: Sequence[int]) -> Tensor:
        """``(n,)`` long: every start state of ``tasks``, concatenated in the order given."""
        states = []
        for k in tasks:
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= int(k) < self.num_tasks:
                raise ValueError(f"unknown task index {k!r}; expected 0..{self.num_tasks - 1}")
            states.extend(self.tasks[int(k)])
        return torch.tensor(states, dtype=torch.long, device=self.mdp.device)

    def task_of(self, state):
        """The task whose start states include ``state`` (int or long tensor); ``-1`` for other states."""
        if isinstance(state, Tensor):
            return self._task_index[state]
        return int(self._task_index[int(state)])

    # ------------------------------------------------------------------ the expert
    @property
    def has_true_reward(self) -> bool:
        return self.true_weights is not None or self._reward is not None

    @property
    def state_action(self) -> bool:
        """Whether the expert's reward depends on the action (:meth:`true_reward` is then ``(S, A)``)."""
        return self._reward is not None and self._reward.dim() == 2

    def true_reward(self) -> Tensor:
        """The expert's reward, ``(S,)``, or ``(S, A)`` when :attr:`state_action`; zero at terminal states.

        Raises:
            ValueError: the world has no expert reward (give ``true_weights``).
        """
        if self.true_weights is not None:
            return self.true_weights @ self.mdp.features_masked.T
        if self._reward is None:
            raise ValueError(
                f"{self.name}: no expert reward; give true_weights (d = {self.mdp.num_features}) in the file or as an "
                "argument (env.true_weights=[...] on the command line)"
            )
        mask = self.mdp.nonterminal
        return self._reward * (mask[:, None] if self.state_action else mask)

    def true_reward_sa(self) -> Tensor:
        """``(S, A)``: :meth:`true_reward` as a state-action table (a state reward repeated over actions)."""
        r = self.true_reward()
        return r if self.state_action else r.unsqueeze(-1).expand(-1, self.mdp.num_actions)

    def reward(self, weights: Tensor | None = None) -> Tensor:
        """``(..., S)`` linear reward ``<w, phi(s)>`` of ``weights`` (default the true weights)."""
        w = self.true_weights if weights is None else weights
        if w is None:
            raise ValueError(f"{self.name}: the expert's reward is not linear in the features; use true_reward()")
        return w @ self.mdp.features_masked.T

    def expert_policy(self, kind: str = "soft", scale: float = 10.0) -> Tensor:
        """``(S, A)``: the soft-optimal policy of ``scale * true_reward`` (``"soft"``) or the optimal one
        (``"optimal"``), as the experiment's expert (:func:`torch_aitl.targets.expert_policy_for`; a
        reward paid on transitions is planned for as such)."""
        from ..targets import expert_policy_for

        return expert_policy_for(self.mdp, self.true_reward(), kind, scale)

    # ----------------------------------------------------------------------- render
    def render(self, policy: Tensor | None = None) -> str:
        """Text picture: a grid of cells (top row first) where the world has :attr:`grid_shape`,
        else a table of states.

        In a grid each cell shows its label (``cell_labels``, else ``#`` for a terminal cell and
        ``.`` otherwise) and, with a ``policy (S, A)``, the most likely action (``action_names``,
        else the action's index); terminal cells get no action. Without a grid, one line per
        state: index, task, terminal mark and the greedy action with its probability.
        """
        mdp = self.mdp
        S, A = mdp.num_states, mdp.num_actions
        if policy is not None:
            policy = policy if isinstance(policy, Tensor) else torch.as_tensor(np.asarray(policy), device=mdp.device)
            if policy.shape != (S, A):
                raise ValueError(f"policy: expected shape ({S}, {A}), got {tuple(policy.shape)}")
            pi = policy.detach().cpu()
            best, prob = pi.argmax(-1).tolist(), pi.amax(-1).tolist()
        names = self.action_names or tuple(str(a) for a in range(A))
        terminal = mdp.terminal.cpu().tolist()
        if self.grid_shape is None:
            lines = ["state task term action p"]
            for s in range(S):
                act = "" if policy is None or terminal[s] else f"{names[best[s]]} {prob[s]:.2f}"
                task = self.task_of(s)
                lines.append(f"{s:5d} {task if task >= 0 else '':>4} {'T' if terminal[s] else ' ':>4} {act}".rstrip())
            return "\n".join(lines)
        rows, cols = self.grid_shape
        width = max(len(n) for n in names)
        lines = []
        for r in range(rows):
            cells = []
            for c in range(cols):
                s = r * cols + c
                label = self.cell_labels[s] if self.cell_labels is not None else ("#" if terminal[s] else ".")
                act = "" if policy is None or terminal[s] else names[best[s]]
                cells.append(f"{label}{act:<{width}}" if policy is not None else label)
            lines.append(" ".join(cells))
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.render()
