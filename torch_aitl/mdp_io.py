"""Bring your own MDP: ``.npz`` files and gymnasium-style discrete environments.

The ``.npz`` format (:func:`save_mdp` / :func:`load_mdp`), one array per field of
:class:`~torch_aitl.mdp.TabularMDP`:

* either ``transitions (S, A, S)`` float, ``transitions[s, a, s'] = T(s' | s, a)``,
  or ``next_states (S, A, K)`` integer and ``next_probs (S, A, K)`` float (sparse successors,
  padded with probability 0);
* ``features (S, d)`` float;
* ``initial (S,)`` float, the start distribution;
* ``terminal (S,)`` bool, optional (default: no terminal state);
* ``gamma``, a 0-d float array (``np.savez(..., gamma=0.9)`` writes one).

Files are read with ``np.load(allow_pickle=False)``: object arrays and pickles are refused, so
loading an untrusted file cannot run code. Arrays with other names are refused too, so that a
misspelt optional array (``terminals``) is an error instead of a silently different MDP.

:func:`mdp_from_gymnasium` converts the ``P[s][a] = [(prob, next_state, reward, terminated), ...]``
tables of gymnasium's toy-text environments (FrozenLake, CliffWalking, Taxi) or a plain dict of
the same shape. gymnasium itself is never imported here.
"""

from __future__ import annotations

import math
import operator
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from .evaluation import DENSE_LIMIT
from .mdp import TabularMDP, Tensor

__all__ = ["NPZ_FORMAT", "GymnasiumMDP", "save_mdp", "load_mdp", "mdp_from_gymnasium"]

NPZ_FORMAT = (
    "an .npz archive with `transitions` (S, A, S) or `next_states` + `next_probs` (S, A, K), "
    "`features` (S, d), `initial` (S,), optional `terminal` (S,) bool, and a scalar `gamma`"
)
_ARRAYS = ("transitions", "next_states", "next_probs", "features", "initial", "terminal", "gamma")
_NDIM = {"transitions": 3, "next_states": 3, "next_probs": 3, "features": 2, "initial": 1, "terminal": 1, "gamma": 0}


def save_mdp(path: str | os.PathLike, mdp: TabularMDP) -> None:
    """Write ``mdp`` to ``path`` in the ``.npz`` format of this module (dtypes are kept).

    ``np.savez`` appends ``.npz`` to a path that lacks it.
    """
    arrays: dict[str, np.ndarray] = {}
    if mdp.is_sparse:
        arrays["next_states"] = mdp.next_states.cpu().numpy()
        arrays["next_probs"] = mdp.next_probs.cpu().numpy()
    else:
        arrays["transitions"] = mdp.transitions.cpu().numpy()
    arrays["features"] = mdp.features.cpu().numpy()
    arrays["initial"] = mdp.initial.cpu().numpy()
    arrays["terminal"] = mdp.terminal.cpu().numpy()
    arrays["gamma"] = np.asarray(mdp.gamma, dtype=np.float64)
    np.savez(path, **arrays)


_ZIP_MAGIC, _NPY_MAGIC, _PICKLE_PROTO = b"PK\x03\x04", b"\x93NUMPY", b"\x80"


def _read_npz(path) -> dict[str, np.ndarray]:
    # numpy reports every file that is neither .npy nor .npz as "pickled data": say what it is instead.
    if hasattr(path, "read"):  # an open binary file (e.g. an in-memory buffer): peek, then rewind
        head = path.read(8)
        path.seek(0)
    else:
        with open(path, "rb") as f:
            head = f.read(8)
    if not head.startswith((_ZIP_MAGIC, _NPY_MAGIC)):
        what = ("a pickle, which is refused (loading one can run code)" if head.startswith(_PICKLE_PROTO)
                else f"not a zip archive (it starts with {head!r}; an .npz file is a zip archive of .npy arrays)")
        raise ValueError(f"{path}: is {what}; expected {NPZ_FORMAT}")
    try:
        archive = np.load(path, allow_pickle=False)
    except ValueError as err:  # numpy's answer to pickles and to files that are not .npy/.npz
        raise ValueError(f"{path}: not a pickle-free .npz archive ({err}); expected {NPZ_FORMAT}") from err
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: holds a single .npy array, expected {NPZ_FORMAT}")
    with archive:
        unknown = sorted(set(archive.files) - set(_ARRAYS))
        if unknown:
            raise ValueError(f"{path}: unexpected arrays {unknown} (found {sorted(archive.files)}); expected {NPZ_FORMAT}")
        out = {}
        for name in archive.files:
            try:
                out[name] = archive[name]
            except ValueError as err:  # object arrays need pickle
                raise ValueError(
                    f"{path}: array `{name}` is an object array, which is refused (no pickle); "
                    f"store plain numeric arrays: {NPZ_FORMAT}"
                ) from err
    return out


def load_mdp(path: str | os.PathLike, *, dtype: torch.dtype | None = None, device: Any = None) -> TabularMDP:
    """Read a :class:`TabularMDP` from an ``.npz`` file in the format of this module.

    Args:
        path: the file.
        dtype: float dtype of the MDP (default: that of the stored ``features``).
        device: where to put it (default: CPU).

    Raises:
        ValueError: naming the array, for a missing, misnamed, object-typed, wrongly typed or
            wrongly shaped array, for a pickle or a file that is not an ``.npz`` archive, and for
            everything :class:`TabularMDP` rejects (probabilities, sums, gamma).
    """
    arrays = _read_npz(path)
    missing = [k for k in ("features", "initial", "gamma") if k not in arrays]
    dense, sparse = "transitions" in arrays, ("next_states" in arrays or "next_probs" in arrays)
    if dense == sparse:
        what = "both `transitions` and `next_states`/`next_probs`" if dense else "no transitions"
        raise ValueError(f"{path}: found {what}; expected exactly one of the two forms in {NPZ_FORMAT}")
    if sparse:
        missing += [k for k in ("next_states", "next_probs") if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing arrays {missing} (found {sorted(arrays)}); expected {NPZ_FORMAT}")
    for name, arr in arrays.items():
        if arr.ndim != _NDIM[name]:
            raise ValueError(f"{path}: `{name}` has shape {arr.shape}, expected {_NDIM[name]} dimensions; {NPZ_FORMAT}")
        allowed = {"next_states": "iu", "terminal": "biu"}.get(name, "fiu")
        if arr.dtype.kind not in allowed:
            want = {"iu": "integer", "biu": "boolean"}.get(allowed, "real numbers")
            raise ValueError(f"{path}: `{name}` has dtype {arr.dtype}, expected {want}; {NPZ_FORMAT}")
    if dtype is None:
        dtype = torch.from_numpy(arrays["features"]).dtype
        if not dtype.is_floating_point:
            dtype = torch.get_default_dtype()
    probs = arrays["transitions"] if dense else arrays["next_probs"]
    # Rows that sum to 1 in float32 need not in float64: check them at the precision they were stored in.
    atol = 1e-4 if probs.dtype.kind == "f" and probs.dtype.itemsize < 8 else None
    try:
        mdp = TabularMDP(
            arrays.get("transitions"), arrays["features"], float(arrays["gamma"]), arrays["initial"],
            arrays.get("terminal"), next_states=arrays.get("next_states"), next_probs=arrays.get("next_probs"),
            dtype=dtype, device=device, atol=atol,
        )
        _check_starts(mdp)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path}: {err}") from err
    return mdp


def _check_starts(mdp: TabularMDP) -> None:
    """Refuse a start distribution that lies entirely on terminal states (every episode would be empty).

    This belongs with the MDP's own checks; it is made here, on the loading paths, until it is.
    """
    live = mdp.initial[~mdp.terminal]
    if not bool((live > 0).any()):
        starts = torch.nonzero(mdp.initial > 0).squeeze(-1).tolist()
        raise ValueError(f"initial: every start state ({starts}) is terminal, so every episode ends before its first "
                         "step; expected start probability on at least one non-terminal state")


class GymnasiumMDP(NamedTuple):
    """What :func:`mdp_from_gymnasium` returns: the MDP and the reward table implied by ``P``.

    Attributes:
        mdp: the :class:`TabularMDP`.
        reward: ``(S, A)`` expected reward ``r(s, a) = sum_k p_k r_k`` (or ``(S,)`` with
            ``state_reward=True``), zero at terminal states (an episode gets nothing there).
    """

    mdp: TabularMDP
    reward: Tensor


def _index_table(table: Any, where: str, kind: str) -> list:
    """The values of a dict keyed ``0..n-1`` or of a list, in order; ``kind`` names the keys."""
    if isinstance(table, Mapping):
        try:
            by_index = {operator.index(k): v for k, v in table.items()}
        except TypeError as err:
            raise ValueError(f"{where}: {kind} keys must be integers 0..n-1, got {list(table)}") from err
        if sorted(by_index) != list(range(len(by_index))):
            raise ValueError(f"{where}: {kind} keys must be 0..{len(by_index) - 1}, got {sorted(by_index)}")
        return [by_index[k] for k in range(len(by_index))]
    if isinstance(table, Sequence) and not isinstance(table, (str, bytes)):
        return list(table)
    raise TypeError(f"{where}: expected a dict or list indexed by {kind}, got {type(table).__name__}")


def _parse_P(P: Any, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validate ``P`` and return ``next_state, prob, reward, terminated``, each ``(S, A, K)``.

    ``K`` is the longest ``P[s][a]`` list; shorter ones are padded with ``(0, s, 0, False)``.
    """
    rows = [_index_table(row, f"P[{s}]", "action") for s, row in enumerate(_index_table(P, "P", "state"))]
    S = len(rows)
    if S == 0:
        raise ValueError("P: has no states")
    A = len(rows[0])
    if A == 0:
        raise ValueError("P[0]: has no actions")
    for s, acts in enumerate(rows):
        if len(acts) != A:
            raise ValueError(f"P[{s}]: has {len(acts)} actions, expected {A} like P[0] (every state needs every action)")
        for a, entries in enumerate(acts):
            if not isinstance(entries, Sequence) or isinstance(entries, (str, bytes)) or len(entries) == 0:
                raise ValueError(f"P[{s}][{a}]: expected a non-empty list of (prob, next_state, reward, terminated), got {entries!r}")
    K = max(len(entries) for acts in rows for entries in acts)
    nxt = np.tile(np.arange(S)[:, None, None], (1, A, K))
    prob, rew, done = np.zeros((S, A, K)), np.zeros((S, A, K)), np.zeros((S, A, K), dtype=bool)
    for s, acts in enumerate(rows):
        for a, entries in enumerate(acts):
            where = f"P[{s}][{a}]"
            for k, entry in enumerate(entries):
                if not isinstance(entry, Sequence) or len(entry) != 4:
                    raise ValueError(f"{where}[{k}]: expected a tuple (prob, next_state, reward, terminated), got {entry!r}")
                try:
                    p, n, r, d = float(entry[0]), operator.index(entry[1]), float(entry[2]), bool(entry[3])
                except (TypeError, ValueError) as err:
                    raise ValueError(f"{where}[{k}]: expected numbers (prob, next_state, reward, terminated), got {entry!r}") from err
                if not (math.isfinite(p) and p >= 0):
                    raise ValueError(f"{where}[{k}]: probability {p} must be finite and >= 0")
                if not 0 <= n < S:
                    raise ValueError(f"{where}[{k}]: next_state {n} outside [0, {S})")
                if not math.isfinite(r):
                    raise ValueError(f"{where}[{k}]: reward {r} must be finite")
                prob[s, a, k], nxt[s, a, k], rew[s, a, k], done[s, a, k] = p, n, r, d
            total = prob[s, a].sum()
            if abs(total - 1.0) > tol:
                raise ValueError(f"{where}: probabilities sum to {total:.6g}, expected 1")
    return nxt, prob, rew, done


def _table_env(obj: Any) -> Any:
    """The environment in ``obj`` that holds a toy-text table ``P``: ``obj`` itself, its ``.unwrapped``,
    or one of the wrappers it is made of (``TimeLimit(OrderEnforcing(...))``); ``None`` for a plain table.

    Raises:
        ValueError: for an environment without any ``P`` table (not a tabular toy-text environment).
    """
    if isinstance(obj, (Mapping, Sequence)):
        return None
    chain, cur = [], obj
    while cur is not None and len(chain) < 64:
        chain.append(cur)
        cur = getattr(cur, "env", None)
    unwrapped = getattr(obj, "unwrapped", None)
    for env in ([unwrapped] if unwrapped is not None else []) + chain:
        if isinstance(getattr(env, "P", None), (Mapping, Sequence)):
            return env
    if unwrapped is not None or len(chain) > 1 or hasattr(obj, "step"):
        names = " -> ".join(type(e).__name__ for e in chain + ([unwrapped] if unwrapped is not None and unwrapped is not chain[-1] else []))
        raise ValueError(f"env_or_P: the environment {names} has no tabular `P` table (also looked in .unwrapped and "
                         "every wrapper); expected a toy-text environment such as FrozenLake, CliffWalking or Taxi, "
                         "or the table P[s][a] = [(prob, next_state, reward, terminated), ...] itself")
    return None


def mdp_from_gymnasium(
    env_or_P: Any,
    features: Any = None,
    gamma: float = 0.99,
    initial: Any = None,
    *,
    state_reward: bool = False,
    done_state: bool = False,
    sparse: bool | None = None,
    dtype: torch.dtype | None = None,
    device: Any = None,
    tol: float = 1e-6,
) -> GymnasiumMDP:
    """Build a :class:`TabularMDP` from a gymnasium-style discrete environment.

    ``P[s][a]`` is a list of ``(prob, next_state, reward, terminated)``, as in
    ``gymnasium.make("FrozenLake-v1").unwrapped.P``; a plain dict or list of that shape works
    without gymnasium installed.

    Terminal states: a state is terminal when some transition reaches it with
    ``terminated=True`` and it is absorbing (every action leads back to it with probability 1),
    as FrozenLake's holes and goal. Some environments end episodes on transitions into states
    that are not absorbing (Taxi's drop-off, CliffWalking's goal); a state mask cannot say
    that, so those raise ``ValueError`` unless ``done_state=True``, which appends one absorbing
    terminal state (index ``S``, zero features) and sends every ``terminated`` transition there.

    The reward table is ``r(s, a) = sum_k p_k r_k`` over ``P[s][a]``, so
    ``soft_value_iteration(mdp, reward, state_action=True)`` plans for the environment's own
    expected discounted return.

    Args:
        env_or_P: an environment, wrapped or not (the ``P`` of its ``.unwrapped`` or of a
            wrapper in its chain is used), or the table ``P`` itself
            (dict or list indexed by state, then by action ``0..A-1``).
        features: ``(S, d)`` state features; default one-hot states ``(S, S)``.
        gamma: discount in ``[0, 1)``.
        initial: ``(S,)`` start distribution; default the environment's
            ``initial_state_distrib`` when it has one, else uniform over non-terminal states.
        state_reward: return an ``(S,)`` state reward instead (ValueError if ``r(s, a)``
            depends on ``a``).
        done_state: append the absorbing terminal state described above.
        sparse: store sparse successors ``(S, A, K)``; default: when ``S > 2048``.
        dtype, device: of the MDP (default dtype: that of floating ``features``, else
            ``torch.get_default_dtype()``).
        tol: how far from 1 a ``P[s][a]`` probability sum may be.

    Returns:
        :class:`GymnasiumMDP` ``(mdp, reward)``.

    Raises:
        ValueError: for ragged or missing states/actions, malformed entries, probabilities not
            summing to 1, out-of-range next states, and terminated transitions into
            non-absorbing states without ``done_state``.
    """
    base = _table_env(env_or_P)
    if base is not None:
        P = base.P
        if initial is None and getattr(base, "initial_state_distrib", None) is not None:
            initial = np.asarray(base.initial_state_distrib, dtype=np.float64)
    else:
        P = env_or_P
    nxt, prob, rew, done = _parse_P(P, tol)
    S, A, K = nxt.shape
    if features is not None:
        phi = features if isinstance(features, Tensor) else torch.as_tensor(np.asarray(features))
        if dtype is None and phi.is_floating_point():
            dtype = phi.dtype
    dtype = torch.get_default_dtype() if dtype is None else dtype

    reward_sa = (prob * rew).sum(-1)
    stay = (prob * (nxt == np.arange(S)[:, None, None])).sum(-1)  # (S, A) probability of staying
    absorbing = (np.abs(stay - 1.0) <= tol).all(-1)

    if done_state:
        nxt = np.where(done, S, nxt)
        nxt = np.concatenate([nxt, np.full((1, A, K), S)], axis=0)
        prob = np.concatenate([prob, np.zeros((1, A, K))], axis=0)
        prob[S, :, 0] = 1.0
        reward_sa = np.concatenate([reward_sa, np.zeros((1, A))], axis=0)
        terminal = np.zeros(S + 1, dtype=bool)
        terminal[S] = True
    else:
        bad = done & (prob > 0) & ~absorbing[nxt]
        if bad.any():
            s, a, k = np.argwhere(bad)[0]
            raise ValueError(
                f"P[{s}][{a}][{k}]: terminated=True into state {nxt[s, a, k]}, which is not absorbing, so no terminal "
                f"mask can end the episode there; pass done_state=True to route terminated transitions to an extra "
                f"absorbing terminal state (index {S})"
            )
        terminal = np.zeros(S, dtype=bool)
        terminal[nxt[done & (prob > 0)]] = True  # entered with terminated=True, and (checked above) absorbing
    n_states = terminal.shape[0]

    if features is None:
        phi = torch.eye(S, dtype=dtype, device=device)
    else:
        phi = phi.to(dtype=dtype, device=device)
        if phi.dim() != 2 or phi.shape[0] != S:
            raise ValueError(f"features: expected shape (S, d) with S = {S} states in P, got {tuple(phi.shape)}")
    if done_state:
        phi = torch.cat([phi, phi.new_zeros(1, phi.shape[1])])

    if initial is None:
        p0 = (~terminal).astype(np.float64)
        if p0.sum() == 0:
            raise ValueError("initial: every state is terminal, so there is no default start distribution; pass initial")
        p0 /= p0.sum()
    else:
        p0 = initial.detach().cpu().double().numpy() if isinstance(initial, Tensor) else np.asarray(initial, dtype=np.float64)
        if p0.shape != (S,):
            raise ValueError(f"initial: expected shape ({S},) for the {S} states in P, got {p0.shape}")
        if done_state:
            p0 = np.concatenate([p0, [0.0]])

    reward_sa = np.where(terminal[:, None], 0.0, reward_sa)
    if state_reward:
        spread = reward_sa.max(-1) - reward_sa.min(-1)
        if (spread > tol).any():
            s = int(np.argmax(spread))
            raise ValueError(
                f"state_reward=True, but the expected reward of state {s} depends on the action "
                f"({reward_sa[s].tolist()}); use the (S, A) table with state_action=True"
            )
        reward_out = reward_sa[:, 0]
    else:
        reward_out = reward_sa

    if sparse is None:
        sparse = n_states > DENSE_LIMIT
    kw = dict(dtype=dtype, device=device)
    if sparse:
        mdp = TabularMDP(None, phi, gamma, p0, terminal, next_states=torch.from_numpy(nxt), next_probs=torch.from_numpy(prob), **kw)
    else:
        T = np.zeros((n_states, A, n_states))
        s_idx, a_idx, _ = np.indices(nxt.shape)
        np.add.at(T, (s_idx, a_idx, nxt), prob)
        mdp = TabularMDP(T, phi, gamma, p0, terminal, **kw)
    _check_starts(mdp)
    return GymnasiumMDP(mdp, torch.as_tensor(reward_out, dtype=dtype, device=device))
