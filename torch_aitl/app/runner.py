"""Run a configured experiment with its logs: ``metrics.csv``, TensorBoard, figures, checkpoints.

Used by ``train.py`` (which first locks the run directory, :mod:`torch_aitl.app.rundir`). Rows are
buffered and written in blocks every ``logging.flush_every`` steps, at least
``logging.flush_seconds`` apart (a block a second at most by default); after each block the files
are synced and a checkpoint is written atomically (write, then rename). The checkpoint records
what the logs hold at that moment: every row, their count, the byte size and SHA-256 of
``metrics.csv``, and TensorBoard's last step. Ctrl-C or SIGTERM lets the current step finish,
writes the block and a checkpoint, and the run reports the signal (``train.py`` exits
``128 + signal``).

``resume=<run dir>`` continues from the checkpoint, after checking the logs against it:
``metrics.csv`` longer than recorded (rows written after the last checkpoint) is cut back to
the record; missing, shorter, cut or altered, it is rewritten from the checkpoint's rows, with a
message saying what was wrong; TensorBoard steps missing since the record are rewritten too.
Every random number is pre-drawn from per-run streams, so the resumed metrics equal those of an
uninterrupted run row for row. Overrides that would change the saved run are refused by name.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import time
from typing import Any, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from ..config import LoggingConfig
from ..experiment import Experiment, build_experiment, build_world, run_batched
from .figures import FigureDrawer
from .records import MetricsLog, TensorBoardLog, format_header, format_rows, tensorboard_last_step

__all__ = ["CHECKPOINT", "RESUME_OVERRIDABLE", "Interrupted", "save_checkpoint", "load_checkpoint",
           "resume_conflicts", "estimate_memory", "available_memory", "check_memory", "run", "run_many"]

CHECKPOINT = "checkpoint.pt"
FORMAT = 2  # 2: the checkpoint records the logs (rows, size, digest, TensorBoard step)
# Keys a resume may change: they change how the run is logged, never what it computes.
RESUME_OVERRIDABLE = ("logging.progress", "logging.figures", "logging.flush_every", "logging.flush_seconds", "threads")


class Interrupted(Exception):
    """Raised inside the run loop by SIGINT/SIGTERM so that logs and a checkpoint get written."""


def save_checkpoint(path: str, exp: Experiment, cfg_yaml: str, *, log: dict | None = None,
                    timing: dict | None = None) -> None:
    """Atomically write the run's state (tensors, ints and strings only: loads with ``weights_only=True``).

    ``log``: what the logs hold (:meth:`~torch_aitl.app.records.MetricsLog.record` plus ``tb_step``);
    ``timing``: ``wall_seconds``, ``loop_seconds``, ``processes`` so far.
    """
    streams = exp.teacher.ctx.streams
    state = {
        "step": exp.t,
        "learner": exp.learner.state_dict(),
        "teacher": exp.teacher.state_dict(),
        # Teachers pre-draw their randomness, but the generators' states travel too, so anything
        # drawn after set-up continues the same streams.
        "rng": {"streams": streams.state_dict(), "torch": torch.get_rng_state()},
        "run_ids": list(exp.run_ids),
        "config": cfg_yaml,
        "log": log or {},
        "timing": timing or {},
        "format": FORMAT,
    }
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    """Load a checkpoint safely (``weights_only=True``: a file from elsewhere cannot run code)."""
    if not os.path.exists(path):
        raise ValueError(f"resume: no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # unpickling refused or corrupt file
        raise ValueError(f"resume: {path} is not a valid torch-aitl checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or state.get("format") not in (1, FORMAT):
        raise ValueError(f"resume: {path} is not a torch-aitl checkpoint (format 1 or {FORMAT})")
    return state


# ----------------------------------------------------------------------------- resume checks


def _override_key(override: str) -> str | None:
    """The config key an override sets (``+a.b=1`` -> ``a.b``); ``None`` for Hydra's own keys."""
    key = override.split("=", 1)[0].lstrip("+~")
    return None if key.startswith("hydra.") or key.startswith("hydra/") or key == "hydra" else key.replace("/", ".")


def _short(value: Any) -> str:
    if OmegaConf.is_config(value):
        value = OmegaConf.to_container(value, resolve=True)
    if isinstance(value, dict) and "name" in value:
        return repr(value["name"])
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def resume_conflicts(saved: DictConfig, given: DictConfig, overrides: Sequence[str]) -> list[str]:
    """The overrides of a resume that would change the saved run: ``"key (saved X, given Y)"`` each.

    ``resume``, Hydra's keys and :data:`RESUME_OVERRIDABLE` are allowed; any other key is allowed
    only where its value equals the saved one.
    """
    out = []
    for ov in overrides:
        key = _override_key(ov)
        if key is None or key == "resume" or key in RESUME_OVERRIDABLE:
            continue
        a, b = OmegaConf.select(saved, key, default=None), OmegaConf.select(given, key, default=None)
        plain = [OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v for v in (a, b)]
        if plain[0] != plain[1]:
            hint = " (a run cannot be extended: its teachers pre-drew randomness for the saved steps)" if key == "steps" else ""
            out.append(f"{key} (saved {_short(a)}, given {_short(b)}){hint}")
    return out


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _describe_damage(data: bytes, expected: bytes) -> str:
    """What differs between ``metrics.csv``'s bytes and the ``expected`` bytes the checkpoint records."""
    if len(data) < len(expected):
        if expected.startswith(data):
            nl = b"\n"
            cut = "" if data.endswith(nl) or not data else ", its last line cut mid-row"
            rows, want_rows = max(data.count(nl) - 1, 0), expected.count(nl) - 1
            return (f"is truncated: {len(data)} bytes, {rows} complete rows, where the checkpoint records "
                    f"{len(expected)} bytes, {want_rows} rows{cut}")
    lines, want = data.split(b"\n"), expected.split(b"\n")
    for i, (x, y) in enumerate(zip(lines, want)):
        if x != y:
            what = "is blank" if not x.strip() else "differs from the checkpoint's row"
            return f"line {i + 1} {what}"
    return f"has {len(data)} bytes where the checkpoint records {len(expected)}"


def _verify_metrics(path: str, log: dict, teacher: str, run_ids: list[int], ckpt: str) -> tuple[tuple, str | None]:
    """Check ``metrics.csv`` against the checkpoint's ``log`` record and make it match.

    Returns the rows ``(steps, tasks, values)`` and a note when the file had to be repaired.

    Raises:
        ValueError: if the checkpoint's own rows do not reproduce its digest.
    """
    steps, tasks, values = (log[k].numpy() for k in ("steps", "tasks", "values"))
    expected = (format_header(log["columns"]) + format_rows(teacher, run_ids, steps, tasks, values)).encode()
    if len(expected) != log["bytes"] or _sha256(expected) != log["sha256"]:
        raise ValueError(f"resume: {ckpt} is damaged: its copy of the metrics rows does not match its digest of "
                         f"{path}; start the run again")
    note = None
    if not os.path.exists(path):
        note = f"resume: {path} is missing"
    else:
        with open(path, "rb") as f:
            data = f.read()
        if data[: len(expected)] != expected:
            note = f"resume: {path} {_describe_damage(data, expected)}"
        elif len(data) > len(expected):
            pass  # rows written after the last checkpoint: recomputed identically below
    if note is not None:
        note += f"; rewrote its {int(log['rows'])} rows (steps 0-{int(steps[-1])}) from {ckpt}"
    # Whatever was there, the file now holds exactly the checkpoint's rows.
    if note is not None or os.path.getsize(path) != len(expected):
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            f.write(expected)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    return (steps, tasks, values), note


def _resume_state(cfg: DictConfig, out_dir: str, overrides: Sequence[str]) -> dict:
    """Load and check the checkpoint of ``resume=<dir>`` (run directory, overrides, format)."""
    resume_dir = str(cfg.resume)
    if os.path.realpath(out_dir) != os.path.realpath(resume_dir):
        raise ValueError(f"resume={resume_dir} writes into {resume_dir}, but the run directory is {out_dir}; "
                         "drop hydra.run.dir (a resumed run writes into its own directory only)")
    path = os.path.join(resume_dir, CHECKPOINT)
    state = load_checkpoint(path)
    if state["format"] < FORMAT or not state.get("log"):
        raise ValueError(f"resume: {path} does not record its logs (checkpoint format {state['format']}), so "
                         "metrics.csv cannot be checked against it; start the run again")
    saved = OmegaConf.create(state["config"])
    conflicts = resume_conflicts(saved, cfg, overrides)
    if conflicts:
        raise ValueError(f"resume: these overrides conflict with the config saved in {path}: " + "; ".join(conflicts)
                         + f". A resume continues the saved run; it accepts only {', '.join(RESUME_OVERRIDABLE)}")
    return state


# ----------------------------------------------------------------------------- memory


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


def _is_car(cfg: DictConfig) -> bool:
    return str((OmegaConf.select(cfg, "env") or {}).get("name", "car")) in ("car", "car_nonlinear")


def estimate_memory(cfg: DictConfig, world=None) -> int | None:
    """Bytes a run of ``cfg`` holds at its peak (``None`` where it cannot be sized).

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
    codes ``(K M H)`` (int32) twice; once: three chunks of ``POOL_CHUNK_BYTES`` when a pool is
    drawn, the kept LU factorisations of an MDP with cycles (``72 S^1.2`` bytes each, the fill
    of a 2D grid's, one per run up to ``linsolve.LU_CACHE_BYTES``), and 600 MiB (imports, the
    world). The factors are calibrated on peak RSS of gridworld runs (docs/own-mdp-cli.md).
    """
    env = OmegaConf.select(cfg, "env") or {}
    R, T = int(cfg.runs), int(cfg.steps)
    M = int(OmegaConf.select(cfg, "teacher.demos_per_start", default=0) or 0)
    if _is_car(cfg):
        from ..envs.car_world import ACTIONS, FEATURE_NAMES

        lanes = env.get("lanes")
        K = (len(lanes) if lanes is not None else 8) * int(env.get("lanes_per_task", 1) or 1)
        rows = int(env.get("rows", 10))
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
    teacher = str(OmegaConf.select(cfg, "teacher.name", default=""))
    per_run = 8 * (3 * S * (A + 2 * d + 4) + K * M * d)
    if teacher in ("agnostic", "blackbox"):
        per_run += 16 * T * (H + 1)
    if teacher == "curriculum":
        per_run += 8 * K * M * H
    once = _FIXED_TABULAR + (3 * POOL_CHUNK_BYTES if M > 0 else 0)
    if mdp.depth is None:  # cycles: the solver keeps one factorisation per run
        once += int(min(linsolve.LU_CACHE_BYTES, min(R, linsolve.LU_CACHE) * 72 * S ** 1.2))
    return R * per_run + once


def check_memory(cfg: DictConfig | Sequence[DictConfig], worlds: Sequence | None = None) -> None:
    """Refuse, naming ``runs``, a run whose estimate exceeds the memory available now.

    A sequence of configs is one batched program: their estimates add up (less the fixed
    overhead, which the one process pays once). ``worlds``: each config's built world, for worlds
    other than the car worlds (:func:`estimate_memory`); without them those are not checked.
    """
    cfgs = list(cfg) if isinstance(cfg, (list, tuple)) else [cfg]
    worlds = list(worlds) if worlds is not None else [None] * len(cfgs)
    needs = [estimate_memory(c, w) for c, w in zip(cfgs, worlds)]
    have = available_memory()
    if any(n is None for n in needs) or have is None:
        return
    need = sum(needs) - sum(_FIXED_CAR if _is_car(c) else _FIXED_TABULAR for c in cfgs[1:])
    if need > have:
        c = cfgs[0]
        jobs = f" in {len(cfgs)} batched jobs" if len(cfgs) > 1 else ""
        raise ValueError(f"runs={int(c.runs)} (x steps={int(c.steps)}){jobs}: the run needs about {need / 2**30:.1f} GiB "
                         f"(estimate), but this machine has {have / 2**30:.1f} GiB available; lower runs or steps, "
                         "or split the runs over several jobs")


# ----------------------------------------------------------------------------- the run


def _hparams(cfg: DictConfig) -> dict[str, Any]:
    flat = {}
    for key in ("steps", "runs", "seed", "env.gamma", "learner.eta", "learner.schedule", "learner.radius",
                "teacher.name", "expert.kind", "expert.scale", "env.name", "reward.name"):
        v = OmegaConf.select(cfg, key)
        flat[key] = v if isinstance(v, (int, float, str, bool)) else str(v)
    flat["init_tasks"] = str(list(cfg.get("init_tasks", [])))
    return flat


class _Job:
    """One experiment of a (batched) run and its logs: ``metrics.csv``, TensorBoard, checkpoints."""

    def __init__(self, cfg: DictConfig, out_dir: str, exp: Experiment, state: dict | None, started: float) -> None:
        self.cfg, self.out_dir, self.exp, self.started = cfg, out_dir, exp, started
        os.makedirs(out_dir, exist_ok=True)
        self.cfg_yaml = OmegaConf.to_yaml(cfg)
        log_cfg = cfg.get("logging", {}) or {}
        self.flush_every = max(1, int(log_cfg.get("flush_every", LoggingConfig.flush_every)))
        self.flush_seconds = float(log_cfg.get("flush_seconds", LoggingConfig.flush_seconds))
        self.flushed_at = -math.inf  # perf_counter() of the last block: the first block is step 0's
        self.figures = bool(log_cfg.get("figures", True))
        self.csv_path, self.ckpt_path = os.path.join(out_dir, "metrics.csv"), os.path.join(out_dir, CHECKPOINT)
        timing = dict(state.get("timing") or {}) if state else {}
        self.wall0, self.loop0 = float(timing.get("wall_seconds", 0.0)), float(timing.get("loop_seconds", 0.0))
        self.processes = int(timing.get("processes", 0)) + 1
        self.loop_start = time.perf_counter()
        self.checkpointed = -1  # the step of this process's last checkpoint

        restore, notes = None, []
        if state is not None:
            if list(state["log"]["columns"]) != exp.columns:
                raise ValueError(f"resume: {self.ckpt_path} records columns {list(state['log']['columns'])}, but the "
                                 f"rebuilt experiment has {exp.columns} (a different torch-aitl version?)")
            restore, note = _verify_metrics(self.csv_path, state["log"], exp.teacher.name, exp.run_ids, self.ckpt_path)
            notes += [note] if note else []
        self.log = MetricsLog(self.csv_path, exp.teacher.name, exp.run_ids, exp.columns, restore=restore)

        self.tb = None
        if log_cfg.get("tensorboard", True):
            tb_dir, replay_from = os.path.join(out_dir, "tb"), None
            if state is not None:
                last = tensorboard_last_step(tb_dir)
                if last < exp.t:  # steps the checkpoint has but TensorBoard lost: written again from its rows
                    replay_from = last + 1
                    notes.append(f"resume: {tb_dir} has steps up to {last}, the checkpoint {exp.t}; "
                                 f"rewrote steps {replay_from}-{exp.t} from {self.ckpt_path}")
            purge = (replay_from if replay_from is not None else exp.t + 1) if state else None
            self.tb = TensorBoardLog(tb_dir, purge_step=purge)
            if replay_from is not None:
                steps, tasks, values = restore
                keep = steps >= replay_from
                self.tb.write_block(exp.columns, steps[keep], tasks[keep], values[keep])
                self.tb.flush()
        for note in notes:
            print(note)

    def due(self) -> bool:
        """Whether ``logging.flush_seconds`` have passed since the last block (checked every
        ``logging.flush_every`` steps): a fast run writes a block a second, not every 10 steps."""
        return time.perf_counter() - self.flushed_at >= self.flush_seconds

    def checkpoint(self, *, durable: bool) -> None:
        """Write the buffered rows, sync the logs, then record them in a checkpoint.

        Periodic checkpoints skip fsync: they carry the rows themselves, so a resume rewrites a
        metrics.csv that lost its tail. The last one (end or signal) is made durable.
        """
        exp, log, tb = self.exp, self.log, self.tb
        block = log.write_pending()
        log.sync(durable=durable)
        if tb is not None:
            if block is not None:
                tb.write_block(exp.columns, *block)
            tb.flush()
        now = time.perf_counter()
        save_checkpoint(self.ckpt_path, exp, self.cfg_yaml,
                        log={**log.record(), "tb_step": exp.t if tb is not None else -1},
                        timing={"wall_seconds": self.wall0 + now - self.started,
                                "loop_seconds": self.loop0 + now - self.loop_start, "processes": self.processes})
        self.checkpointed = exp.t
        self.flushed_at = time.perf_counter()

    def interrupted(self, signum: int) -> dict[str, Any]:
        self.log.close()
        if self.tb is not None:
            self.tb.close()
        exp, name = self.exp, signal.Signals(signum).name
        print(f"interrupted ({name}) at step {exp.t}/{exp.steps}; logs written, checkpoint at step {exp.t}. "
              f"Continue with: python train.py resume={self.out_dir}")
        return {"interrupted": True, "signal": name, "signal_number": int(signum), "step": exp.t,
                "steps": exp.steps, "out_dir": self.out_dir}

    def outcome(self) -> None:
        """The output policy's quality (:meth:`Experiment.summary`), for :meth:`finish`."""
        exp = self.exp
        self.summary: dict[str, Any] = {"teacher": exp.teacher.name, "runs": exp.runs, "steps": exp.steps,
                                        "finished": True}
        self.summary.update(exp.summary())

    def finish(self, loop_seconds: float, figures: tuple[list, list] | None = None) -> dict[str, Any]:
        """TensorBoard's figures (``(requests, sizes)``, already drawn) and config, and ``summary.json``."""
        exp = self.exp
        summary = self.summary
        self.log.close()
        if figures is not None:
            requests, sizes = figures
            if self.tb is not None:
                for r, (width, height) in zip(requests, sizes):
                    with open(r["path"], "rb") as f:  # TensorBoard gets the bytes of the file
                        self.tb.add_png(f"figures/{r['kind']}", f.read(), width, height, exp.t)
        summary.update({
            "wall_seconds": self.wall0 + time.perf_counter() - self.started,
            "loop_seconds": self.loop0 + loop_seconds,
            "processes": self.processes,
            "timing": "wall_seconds: the whole run, from each process's start (the import of torch_aitl.app) to this summary, "
                      "summed over its processes (resumes); loop_seconds: the teaching loop with its logging and "
                      "checkpoints only, summed likewise; processes: how many processes ran it (the jobs of a "
                      "batched sweep share one process, its loop and its start-up)",
        })
        if self.tb is not None:
            self.tb.add_config(self.cfg_yaml, _hparams(self.cfg), {k: v for k, v in summary.items() if isinstance(v, float)})
            self.tb.close()
        with open(os.path.join(self.out_dir, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        return summary


def run(cfg: DictConfig, out_dir: str, *, overrides: Sequence[str] = (), started: float | None = None) -> dict[str, Any]:
    """Run (or resume) the experiment of ``cfg`` and write its logs to ``out_dir``; returns the summary.

    Args:
        overrides: the command line's overrides (checked against the saved config on resume).
        started: ``time.perf_counter()`` when the process started (default: now), for the wall time.

    Returns:
        The summary (also ``summary.json``); for an interrupted run ``{"interrupted": True,
        "signal": name, "signal_number": n, "step": t, ...}`` and no ``summary.json``.

    Raises:
        ValueError: a resume that conflicts with the saved run or whose checkpoint is unusable, or
            a run too big for the memory available.
    """
    return run_many([cfg], [out_dir], overrides=overrides, started=started)[0]


def _prepare(cfgs, out_dirs, overrides) -> tuple:
    """:func:`run_many`'s checks: ``("finished", [summary])`` for a resume of a finished run, else
    ``("run", cfgs, resume state or None)`` (a resume's config is the saved one)."""
    if len(cfgs) != len(out_dirs) or not cfgs:
        raise ValueError(f"run_many: expected one run directory per config, got {len(cfgs)} configs and "
                         f"{len(out_dirs)} directories")
    state = None
    if len(cfgs) == 1 and cfgs[0].get("resume"):
        cfg, out_dir = cfgs[0], out_dirs[0]
        state = _resume_state(cfg, out_dir, overrides)
        given, cfg = cfg, OmegaConf.create(state["config"])
        for key in {_override_key(ov) for ov in overrides} & set(RESUME_OVERRIDABLE):  # they take effect
            OmegaConf.update(cfg, key, OmegaConf.select(given, key), force_add=True)
        if os.path.exists(os.path.join(out_dir, "summary.json")) and int(state["step"]) >= int(cfg.steps):
            print(f"resume: the run in {out_dir} already finished ({cfg.steps} steps); nothing to do")
            with open(os.path.join(out_dir, "summary.json")) as f:
                return "finished", [json.load(f)]
        cfgs = [cfg]
    elif any(c.get("resume") for c in cfgs):
        raise ValueError("run_many: a resume continues one run; resume the runs one at a time")
    check_memory(cfgs)
    return "run", cfgs, state


def run_many(cfgs: Sequence[DictConfig], out_dirs: Sequence[str], *, overrides: Sequence[str] = (),
             started: float | None = None, shared: dict | None = None) -> list[dict[str, Any]]:
    """Run several experiments as ONE batched program, each with its own logs in its own directory.

    The experiments share what their configs share (world, target, initial fit:
    :func:`~torch_aitl.experiment.build_experiments`) and step in lockstep
    (:func:`~torch_aitl.experiment.run_batched`); every directory gets exactly what :func:`run`
    alone would write there (the rows are those of the experiment run alone). A signal stops all
    of them after the current step, each with its logs and a checkpoint, so that each can be
    resumed alone (``resume=<its dir>``). Only :func:`run` (one config) resumes.
    ``shared``: :func:`~torch_aitl.experiment.build_world`'s cache of worlds already built for these
    configs (the launcher's memory check), used instead of building them again.

    Returns:
        one summary per config, as :func:`run`'s (all interrupted, or all finished).
    """
    prepared = _prepare(cfgs, out_dirs, overrides)
    if prepared[0] == "finished":
        return prepared[1]
    _, cfgs, state = prepared
    started = time.perf_counter() if started is None else started
    figures = any(bool((c.get("logging", {}) or {}).get("figures", True)) for c in cfgs)
    drawer = FigureDrawer() if figures else None  # imports matplotlib while the run teaches
    try:
        return _run_many(cfgs, out_dirs, state, started, {} if shared is None else shared, drawer)
    finally:
        if drawer is not None:
            drawer.close()


def _run_many(cfgs, out_dirs, state, started, shared: dict, drawer: FigureDrawer | None) -> list[dict[str, Any]]:
    # shared: build_experiment's sharing (the world first: sized before anything else is built)
    check_memory(cfgs, [build_world(c, shared=shared) for c in cfgs])
    if state is not None:
        exp = build_experiment(cfgs[0], run_ids=state["run_ids"], shared=shared)
        exp.learner.load_state_dict(state["learner"])
        exp.teacher.load_state_dict(state["teacher"])
        exp.teacher.ctx.streams.load_state_dict(state["rng"]["streams"])
        torch.set_rng_state(state["rng"]["torch"])
        exp.t = int(state["step"])
        exps = [exp]
    else:
        exps = [build_experiment(c, shared=shared) for c in cfgs]
    jobs = [_Job(c, d, e, state, started) for c, d, e in zip(cfgs, out_dirs, exps)]

    bar = None
    if all((c.get("logging", {}) or {}).get("progress", True) for c in cfgs):
        from tqdm import tqdm  # not tqdm.auto: its notebook detection imports IPython where installed

        e0 = exps[0]
        desc = f"{e0.teacher.name} x{e0.runs} runs" if len(exps) == 1 else f"{len(exps)} jobs x{e0.runs} runs"
        bar = tqdm(total=max(e.steps for e in exps), initial=e0.t, desc=desc, unit="step")

    stop: dict[str, int] = {}

    def on_step_of(i: int):
        job = jobs[i]

        def on_step(t: int, row: dict) -> None:
            exp = job.exp
            job.log.add(t, row)
            # Checkpoints are written only here, between steps, where learner, teacher and logs agree.
            if stop or t == exp.steps or (t % job.flush_every == 0 and job.due()):
                job.checkpoint(durable=bool(stop) or t == exp.steps)
            # The loop reports the experiments of a step in order: after the last one every job
            # stands at step t, the only place where all of them can stop together.
            if i != max(j for j, e in enumerate(exps) if e.steps >= t):
                return
            if bar is not None and t > 0:
                bar.update(1)
                if t % job.flush_every == 0:
                    bar.set_postfix(lambda_dist=f"{float(row['lambda_dist'].mean()):.3g}")
            if stop:
                for other in jobs:  # a signal that came mid-step reached some jobs after their rows
                    if other.checkpointed != other.exp.t:
                        other.checkpoint(durable=True)
                raise Interrupted()

        return on_step

    def on_signal(signum, frame):
        # Deferred: the step in progress finishes and is logged before the run stops.
        stop["signal"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    loop_start = time.perf_counter()
    for job in jobs:
        job.loop_start = loop_start
    try:
        if any(e.t < e.steps for e in exps):
            run_batched(exps, [on_step_of(i) for i in range(len(exps))])
        else:  # the last checkpoint was the final step; only the summary and figures were missing
            for job in jobs:
                job.checkpoint(durable=True)
    except Interrupted:
        pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if bar is not None:
            bar.close()
    loop_seconds = time.perf_counter() - loop_start
    if stop:
        return [job.interrupted(stop["signal"]) for job in jobs]
    summaries = []
    for job in jobs:
        job.outcome()
        figures = None
        if job.figures:
            requests = _figure_requests(job.out_dir, job.exp, job.log)
            figures = requests, drawer.draw(requests)
        summaries.append(job.finish(loop_seconds, figures))
    return summaries


def _figure_requests(out_dir: str, exp: Experiment, log: MetricsLog) -> list[dict[str, Any]]:
    """The two figures of a finished run as :func:`torch_aitl.app.plots.draw` requests."""
    tables = log.tables()
    p = exp.probes
    init = "".join(f"T{k}" for k in exp.init_tasks) or "none"
    drawn = ["lambda_dist", *(f"mu_dist_T{k}" for k in p.mu_tasks), *(f"mu_gap_{f}" for f in p.feature_gaps)]
    curves = {k: {c: v[c] for c in drawn if c in v} for k, v in tables.items()}
    return [
        {"kind": "convergence", "tables": curves, "mu_tasks": tuple(p.mu_tasks), "features": tuple(p.feature_gaps),
         "path": os.path.join(out_dir, "convergence.png"), "dpi": 110},
        {"kind": "curriculum", "task_tables": {f"{k}, initial skills {init}": v["task"] for k, v in tables.items()},
         "num_tasks": exp.world.num_tasks, "path": os.path.join(out_dir, "curriculum.png"), "dpi": 110},
    ]
