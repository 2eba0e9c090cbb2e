"""What a run will need before it starts: the memory estimate, checked against what the machine has.

:func:`check_memory` refuses, in one line naming ``runs``, a run (or a batched program of
runs) whose :func:`estimate_memory` exceeds the memory available now.
"""

from __future__ import annotations

import os
from typing import Sequence

from ..config import Config, load_config

__all__ = ["available_memory", "estimate_memory", "check_memory"]


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (``MemAvailable``, else free pages); ``None`` if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


#: What :func:`estimate_memory` counts once per process (imports, the world): car worlds, other worlds.
_FIXED_CAR, _FIXED_TABULAR = 200 << 20, 600 << 20


def _is_car(c: Config) -> bool:
    return c.env.name in ("car", "car_nonlinear")


def estimate_memory(cfg, world=None) -> int | None:
    """Bytes a run of ``cfg`` (a :class:`~torch_aitl.config.Config`, or any config
    :func:`~torch_aitl.config.load_config` reads) holds at its peak (``None`` where it cannot be sized).

    A car world is sized from ``cfg`` alone. Per run: the teacher's pre-drawn uniforms and
    demonstrations ``(T, 2H + 1 + d)``, the learner's policy, values and feature expectations
    ``(S, A + d)`` with the solver's temporaries, the assistive pool ``(K N, d + 2H)``, and the
    logged rows ``(T, C)`` held three times (history, log, checkpoint); each float 8 bytes, plus
    200 MiB.

    Any other world needs its ``world`` (:func:`torch_aitl.experiment.build_world`; the MDP
    itself is then already in memory). Per run: policy, values and feature expectations
    ``(S, A + 2d + 4)`` three times, the expert pool's discounted counts ``(K M, d)`` (``K``
    start states, ``M = teacher.demos_per_start``), for the agnostic and blackbox teachers their
    pre-drawn uniforms ``(T, H + 1)`` twice, for the curriculum teacher its pool's ``(s, a)``
    codes ``(K M H)`` (int32) twice, under the ``H``-step model (``learner.horizon``) its
    time-indexed tables (:func:`_finite_horizon_per_run`, also once for the target); once: three chunks of ``POOL_CHUNK_BYTES`` when a pool is
    drawn, the kept LU factorisations of an MDP with cycles (``72 S^1.2`` bytes each, the fill
    of a 2D grid's, one per run up to ``linsolve.LU_CACHE_BYTES``), and 600 MiB (imports, the
    world). The factors are calibrated on peak RSS of gridworld runs (docs/own-mdp-cli.md).
    """
    c = load_config(cfg)
    R, T = c.runs, c.steps
    M = int(getattr(c.teacher, "demos_per_start", 0) or 0)
    if _is_car(c):
        from ..envs.car_world import ACTIONS, FEATURE_NAMES

        lanes = c.env.lanes
        K = (len(lanes) if lanes is not None else 8) * int(c.env.lanes_per_task or 1)
        rows = c.env.rows
        S, A, d, H = K * rows * 2 + 1, len(ACTIONS), len(FEATURE_NAMES), rows + 1
        C = 20
        per_run = T * (2 * H + 1 + d) + 8 * S * (A + d) + 3 * K * (M + 1) * (d + 2 * H) + 3 * (T + 1) * C
        return 8 * R * per_run + _FIXED_CAR
    if world is None:
        return None
    from .. import linsolve
    from ..teachers import POOL_CHUNK_BYTES

    mdp = world.mdp
    S, A, d, H = mdp.num_states, mdp.num_actions, mdp.num_features, int(world.horizon)
    K = int((mdp.initial > 0).sum())
    teacher = c.teacher.name
    per_run = 8 * (3 * S * (A + 2 * d + 4) + K * M * d)
    if teacher in ("agnostic", "blackbox"):
        per_run += 16 * T * (H + 1)
    if teacher == "curriculum":
        per_run += 8 * K * M * H
    once = _FIXED_TABULAR + (3 * POOL_CHUNK_BYTES if M > 0 else 0)
    if mdp.depth is None:  # cycles: the solver keeps one factorisation per run
        once += int(min(linsolve.LU_CACHE_BYTES, min(R, linsolve.LU_CACHE) * 72 * S ** 1.2))
    return R * (per_run + _finite_horizon_per_run(c, world)) + once + _finite_horizon_per_run(c, world)


def _finite_horizon_per_run(c: Config, world) -> int:
    """Bytes of a run's time-indexed tables under the ``H``-step model (``learner.horizon``):
    its soft VI's log-policy and values and its state occupancies, ``(H, S, A + 2)``, six times
    (the refresh's temporaries; calibrated on peak RSS of gridworld runs at H = 500 and 2000,
    docs/own-mdp-cli.md); the expert's target holds one more set. 0 for the infinite model."""
    from ..experiment import model_horizon

    H = model_horizon(c, world)
    if H is None:
        return 0
    mdp = world.mdp
    return 8 * 6 * int(H) * mdp.num_states * (mdp.num_actions + 2)


def _largest_key(c: Config, world) -> str:
    """The config key that scales the estimate most: ``runs``, or the finite horizon's."""
    if world is None or _finite_horizon_per_run(c, world) * c.runs < (estimate_memory(c, world) or 0) / 2:
        return f"runs={c.runs} (x steps={c.steps})"
    return (f"env.horizon={int(world.horizon)} with learner.horizon={c.learner.horizon} (x runs={c.runs}: "
            f"(H, S, A) tables per run)")


def check_memory(cfg, worlds: Sequence | None = None) -> None:
    """Refuse, naming ``runs``, a run whose estimate exceeds the memory available now.

    A sequence of configs is one batched program: their estimates add up (less the fixed
    overhead, which the one process pays once). ``worlds``: each config's built world, for worlds
    other than the car worlds (:func:`estimate_memory`); without them those are not checked.
    """
    cfgs = [load_config(c) for c in (cfg if isinstance(cfg, (list, tuple)) else [cfg])]
    worlds = list(worlds) if worlds is not None else [None] * len(cfgs)
    needs = [estimate_memory(c, w) for c, w in zip(cfgs, worlds)]
    have = available_memory()
    if any(n is None for n in needs) or have is None:
        return
    need = sum(needs) - sum(_FIXED_CAR if _is_car(c) else _FIXED_TABULAR for c in cfgs[1:])
    if need > have:
        c = cfgs[0]
        jobs = f" in {len(cfgs)} batched jobs" if len(cfgs) > 1 else ""
        key = _largest_key(c, worlds[0])
        lower = "lower env.horizon or runs, or learner.horizon=infinite" if key.startswith("env.horizon") else \
            "lower runs or steps, or split the runs over several jobs"
        raise ValueError(f"{key}{jobs}: the run needs about {need / 2**30:.1f} GiB "
                         f"(estimate), but this machine has {have / 2**30:.1f} GiB available; {lower}")
