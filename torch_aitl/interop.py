"""The field's MDPs and demonstrations as inputs: seals' tabular models, imitation's trajectories,
gymnasium ``(obs, acts)`` episodes, and back.

* :func:`mdp_from_tabular_model`: any object with seals' ``TabularModelPOMDP`` attributes
  (``transition_matrix (S, A, S)``, ``reward_matrix (S,)``, ``(S, A)`` or ``(S, A, S)``,
  ``initial_state_dist (S,)``, ``horizon``) as a :class:`~torch_aitl.mdp.TabularMDP`, the
  environment's reward (the expert's) and its horizon. seals itself is not needed.
* :func:`demonstrations_from_imitation`: imitation's trajectories (a sequence of objects with
  ``obs (L + 1, ...)`` and ``acts (L,)``, like ``imitation.data.types.Trajectory``; or a path
  written by ``imitation.data.serialize.save``) as :class:`~torch_aitl.demonstrations.Demonstrations`.
  The old ``.npz`` format is read with numpy alone; a HuggingFace ``datasets`` directory (the
  current format) needs ``pyarrow`` (the ``imitation`` extra), an old pickle needs imitation.
* :func:`demonstrations_from_episodes`: recorded episodes of a toy-text gymnasium environment,
  pairs ``(obs, acts)`` with integer observations (the state indices).
* :func:`to_imitation` / :func:`save_imitation_npz`: back to imitation's ``Trajectory`` objects
  (imitation installed) or to its ``.npz`` file (numpy only), which ``serialize.load`` reads.

Observations that are vectors (seals' POMDPs observe ``observation_matrix[s]``) are mapped to
state indices through ``observations (S, k)``, whose rows must be distinct.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from .demonstrations import Demonstrations
from .mdp import TabularMDP, Tensor

__all__ = ["TabularModel", "mdp_from_tabular_model", "demonstrations_from_imitation", "demonstrations_from_episodes",
           "to_imitation", "save_imitation_npz", "IMITATION_HINT"]

#: What to install for the readers that need more than numpy.
IMITATION_HINT = "pip install 'torch-aitl[imitation]'"


class TabularModel(NamedTuple):
    """What :func:`mdp_from_tabular_model` returns.

    Attributes:
        mdp: the :class:`TabularMDP` (no terminal states: seals' episodes end at the horizon).
        reward: ``(S,)`` the environment's state reward, or ``(S, A)`` its expected reward
            ``sum_s' T(s'|s, a) R(s, a, s')`` when it depends on the action.
        horizon: the environment's ``horizon`` (``None`` for an infinite one).
    """

    mdp: TabularMDP
    reward: Tensor
    horizon: int | None


def mdp_from_tabular_model(model: Any, *, features: Any = None, gamma: float = 1.0, dtype: torch.dtype = torch.float64,
                           device: Any = None, renormalize: bool = True) -> TabularModel:
    """Build a :class:`TabularMDP` from a seals-style tabular model (``gymnasium.make("seals/CliffWorld-v0").unwrapped``).

    Args:
        model: any object with ``transition_matrix (S, A, S)``, ``reward_matrix`` (``(S,)``,
            ``(S, A)`` or ``(S, A, S)``), ``initial_state_dist (S,)`` and ``horizon``.
        features: ``(S, d)``; default the model's ``observation_matrix`` (a POMDP's observations,
            what imitation's reward nets see) or else its ``feature_matrix``, else one-hot states.
        gamma: discount in ``[0, 1]``; 1 (imitation's default) needs the finite ``horizon``.
        dtype, device: of the MDP.
        renormalize: divide the rows of ``T`` by their sums after checking them at the precision
            they were made in (seals' random MDPs are float32, rows off 1 by up to ``3e-8``).

    Raises:
        TypeError: for an object without those attributes (naming the missing ones).
        ValueError: naming the field, for wrong shapes or invalid probabilities.
    """
    missing = [k for k in ("transition_matrix", "reward_matrix", "initial_state_dist", "horizon") if not hasattr(model, k)]
    if missing:
        raise TypeError(f"model: expected a tabular model with transition_matrix, reward_matrix, initial_state_dist and "
                        f"horizon (seals' TabularModelPOMDP), got {type(model).__name__} without {missing}")
    T = np.asarray(model.transition_matrix)
    R = np.asarray(model.reward_matrix)
    if T.ndim != 3 or T.shape[0] != T.shape[2]:
        raise ValueError(f"transition_matrix: expected shape (S, A, S), got {T.shape}")
    S, A = T.shape[:2]
    if R.shape != T.shape[:R.ndim] or R.ndim == 0:
        raise ValueError(f"reward_matrix: expected shape (S,), (S, A) or (S, A, S) = prefix of {T.shape}, got {R.shape}")
    if features is None:
        for key in ("observation_matrix", "feature_matrix"):
            f = getattr(model, key, None)
            if f is not None:
                features = np.asarray(f)
                break
        else:
            features = np.eye(S)
    phi = features if isinstance(features, Tensor) else torch.as_tensor(np.asarray(features, dtype=np.float64))
    if phi.dim() != 2 or phi.shape[0] != S:
        raise ValueError(f"features: expected shape (S, d) with S = {S}, got {tuple(phi.shape)}")
    horizon = model.horizon
    if horizon is not None:
        horizon = int(horizon)
    mdp = TabularMDP(torch.from_numpy(T), phi.to(dtype), gamma, torch.from_numpy(np.asarray(model.initial_state_dist)),
                     dtype=dtype, device=device, renormalize=renormalize)
    if R.ndim == 3:  # expected reward of (s, a)
        R = (T * R).sum(-1)
    if R.ndim == 2 and np.allclose(R, R[:, :1], rtol=0, atol=0):
        R = R[:, 0]
    return TabularModel(mdp, torch.as_tensor(R, dtype=dtype, device=device), horizon)


def _to_states(obs: np.ndarray, observations: Any, where: str) -> np.ndarray:
    """``obs (L, ...)`` as state indices ``(L,)``: integers as they are, vectors through ``observations``."""
    obs = np.asarray(obs)
    if obs.ndim == 1 or (obs.ndim == 2 and obs.shape[1] == 1 and observations is None):
        flat = obs.reshape(-1)
        if flat.dtype.kind == "f":
            if not np.all(flat == np.round(flat)):
                raise ValueError(f"{where}: observations are not integer state indices; pass observations= (S, k) to map "
                                 "vector observations to states")
            flat = flat.astype(np.int64)
        if flat.dtype.kind not in "iu":
            raise ValueError(f"{where}: expected integer state indices, got dtype {flat.dtype}")
        return flat.astype(np.int64)
    if observations is None:
        raise ValueError(f"{where}: observations of shape {obs.shape[1:]} are vectors; pass observations= (S, k) "
                         "(e.g. the model's observation_matrix) to map them to state indices")
    table = np.asarray(observations.cpu() if isinstance(observations, Tensor) else observations, dtype=np.float64)
    flat = obs.reshape(obs.shape[0], -1).astype(np.float64)
    if table.ndim != 2 or table.shape[1] != flat.shape[1]:
        raise ValueError(f"observations: expected (S, k) with k = {flat.shape[1]}, got {table.shape}")
    if len(np.unique(table, axis=0)) != len(table):
        raise ValueError("observations: two states have the same observation row, so observations do not identify states")
    match = (flat[:, None, :] == table[None, :, :]).all(-1)  # (L, S)
    bad = ~match.any(-1)
    if bad.any():
        raise ValueError(f"{where}: observation {int(np.argmax(bad))} is no row of observations (another environment?)")
    return match.argmax(-1)


def _pack(episodes: list[tuple[np.ndarray, np.ndarray]], num_states: int | None, num_actions: int | None
          ) -> Demonstrations:
    """Padded :class:`Demonstrations` from per-episode ``(states (L + 1,), actions (L,))``."""
    if not episodes:
        raise ValueError("trajectories: none given")
    H = max(len(a) for _, a in episodes)
    N = len(episodes)
    states = np.full((N, H + 1), -1, dtype=np.int64)
    actions = np.full((N, H), -1, dtype=np.int64)
    lengths = np.zeros(N, dtype=np.int64)
    for i, (s, a) in enumerate(episodes):
        L = len(a)
        states[i, :L + 1], actions[i, :L], lengths[i] = s, a, L
    for name, arr, n in (("state", states, num_states), ("action", actions, num_actions)):
        if n is not None and (arr.max(initial=-1) >= n):
            i = int(np.argwhere(arr >= n)[0][0])
            raise ValueError(f"trajectory {i}: {name} index {int(arr.max())} outside [0, {n})")
    return Demonstrations(torch.from_numpy(states), torch.from_numpy(actions), torch.from_numpy(lengths))


def _episode(obs: Any, acts: Any, observations: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(acts)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1 or (a.size and a.dtype.kind not in "iu" and not np.all(a == np.round(a))):
        raise ValueError(f"{where}: expected discrete actions (L,), got shape {a.shape} and dtype {a.dtype}")
    s = _to_states(obs, observations, where)
    if len(s) != len(a) + 1:
        raise ValueError(f"{where}: expected L + 1 = {len(a) + 1} observations for L = {len(a)} actions (the last one "
                         f"after the last action), got {len(s)}")
    return s, a.astype(np.int64)


def demonstrations_from_episodes(episodes: Sequence[Any], *, observations: Any = None, mdp: TabularMDP | None = None
                                 ) -> Demonstrations:
    """Demonstrations from recorded gymnasium episodes: each a pair ``(obs, acts)`` or a mapping with
    ``obs`` and ``acts``, ``obs (L + 1,)`` (the reset observation, then one per step) and ``acts (L,)``.

    ``observations (S, k)`` maps vector observations to states; ``mdp`` checks the indices.
    """
    out = []
    for i, ep in enumerate(episodes):
        if isinstance(ep, Mapping):
            obs, acts = ep["obs"], ep["acts"]
        elif hasattr(ep, "obs") and hasattr(ep, "acts"):
            obs, acts = ep.obs, ep.acts
        else:
            obs, acts = ep
        out.append(_episode(obs, acts, observations, f"episode {i}"))
    return _pack(out, None if mdp is None else mdp.num_states, None if mdp is None else mdp.num_actions)


def _read_npz(path: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """imitation's old ``.npz`` trajectories (``obs``, ``acts``, ``indices``), without pickle."""
    with np.load(path, allow_pickle=False) as f:
        missing = {"obs", "acts", "indices"} - set(f.files)
        if missing:
            raise ValueError(f"{path}: missing arrays {sorted(missing)}; expected imitation's trajectory .npz (obs, acts, "
                             "indices, terminal, infos)")
        obs, acts, idx = f["obs"], f["acts"], f["indices"]
    n = len(idx) + 1
    return list(zip(np.split(obs, idx + np.arange(1, n)), np.split(acts, idx)))


def _read_arrow_dir(path: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """A HuggingFace ``datasets`` directory (``save_to_disk``): its ``*.arrow`` files, read with pyarrow."""
    try:
        import pyarrow as pa
    except ImportError:
        raise ImportError(f"{path}: reading imitation's trajectory directories (HuggingFace datasets) needs pyarrow: "
                          f"{IMITATION_HINT}") from None
    files = sorted(glob.glob(os.path.join(path, "*.arrow")))
    if not files:
        raise ValueError(f"{path}: no .arrow files; expected a directory written by imitation.data.serialize.save")
    out = []
    for name in files:
        with pa.memory_map(name) as src:
            try:
                table = pa.ipc.open_stream(src).read_all()
            except pa.ArrowInvalid:
                table = pa.ipc.open_file(src).read_all()
        if not {"obs", "acts"} <= set(table.column_names):
            raise ValueError(f"{name}: columns {table.column_names}, expected obs and acts (imitation trajectories)")
        for obs, acts in zip(table.column("obs").to_pylist(), table.column("acts").to_pylist()):
            out.append((np.asarray(obs), np.asarray(acts)))
    return out


def demonstrations_from_imitation(source: Any, *, observations: Any = None, mdp: TabularMDP | None = None
                                  ) -> Demonstrations:
    """Demonstrations from imitation's trajectories.

    Args:
        source: a sequence of trajectories (objects with ``obs (L + 1, ...)`` and ``acts (L,)``:
            ``imitation.data.types.Trajectory``, ``TrajectoryWithRew``), or a path written by
            ``imitation.data.serialize.save``: a HuggingFace ``datasets`` directory (needs
            pyarrow), an old ``.npz`` (numpy only) or an old pickle (needs imitation).
        observations: ``(S, k)`` for vector observations (seals' ``observation_matrix``).
        mdp: checks the state and action indices against it.

    Raises:
        ImportError: with the extra to install, where a format needs more than numpy.
        ValueError: for a malformed file or trajectory (naming it).
    """
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if os.path.isdir(path):
            episodes = _read_arrow_dir(path)
        elif path.endswith(".npz"):
            episodes = _read_npz(path)
        elif os.path.exists(path):
            try:
                from imitation.data import serialize
            except ImportError:
                raise ImportError(f"{path}: reading imitation's pickled trajectories needs imitation: {IMITATION_HINT}") from None
            return demonstrations_from_imitation(list(serialize.load(path)), observations=observations, mdp=mdp)
        else:
            raise ValueError(f"{path}: no such file or directory")
        where = [f"{path}: trajectory {i}" for i in range(len(episodes))]
        out = [_episode(o, a, observations, w) for (o, a), w in zip(episodes, where)]
    else:
        out = []
        for i, traj in enumerate(source):
            if not (hasattr(traj, "obs") and hasattr(traj, "acts")):
                raise TypeError(f"trajectory {i}: expected an object with obs and acts (imitation's Trajectory), got "
                                f"{type(traj).__name__}")
            out.append(_episode(traj.obs, traj.acts, observations, f"trajectory {i}"))
    return _pack(out, None if mdp is None else mdp.num_states, None if mdp is None else mdp.num_actions)


def _episodes_of(demos: Demonstrations, observations: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    table = None if observations is None else np.asarray(observations.cpu() if isinstance(observations, Tensor)
                                                         else observations)
    out = []
    for s, a, L in zip(demos.states.cpu().numpy(), demos.actions.cpu().numpy(), demos.lengths.cpu().numpy()):
        st = s[:L + 1]
        out.append((st if table is None else table[st], a[:L]))
    return out


def to_imitation(demos: Demonstrations, *, observations: Any = None, terminal: bool = True) -> list:
    """The demonstrations as imitation's ``Trajectory`` objects (``obs`` the state indices, or
    ``observations[s]`` rows for vector observations; ``terminal`` the flag of every one).

    Raises:
        ImportError: without imitation installed (:func:`save_imitation_npz` needs only numpy).
    """
    try:
        from imitation.data.types import Trajectory
    except ImportError:
        raise ImportError(f"to_imitation needs imitation ({IMITATION_HINT}); save_imitation_npz writes its file format "
                          "with numpy alone") from None
    return [Trajectory(obs=o, acts=a, infos=None, terminal=terminal) for o, a in _episodes_of(demos, observations)]


def save_imitation_npz(path: str | os.PathLike, demos: Demonstrations, *, observations: Any = None,
                       terminal: bool = True) -> None:
    """Write the demonstrations in imitation's ``.npz`` trajectory format (``obs``, ``acts``,
    ``indices``, ``terminal``, ``infos``), which ``imitation.data.serialize.load`` reads
    (and :func:`demonstrations_from_imitation`)."""
    eps = _episodes_of(demos, observations)
    lengths = [len(a) for _, a in eps]
    infos = np.empty(sum(lengths), dtype=object)
    infos[:] = [{} for _ in range(len(infos))]
    np.savez_compressed(path, obs=np.concatenate([o for o, _ in eps]), acts=np.concatenate([a for _, a in eps]),
                        indices=np.cumsum(lengths[:-1]).astype(np.int64), terminal=np.full(len(eps), terminal),
                        infos=infos)
