"""The run loop: one experiment, or several as one batched program, with signals and a progress bar.

Each experiment's logs are a :class:`~torch_aitl.app.job.Job`; checkpoints and resume checks are
:mod:`torch_aitl.app.checkpoints`, the memory estimate :mod:`torch_aitl.app.resources`, the
figures :mod:`torch_aitl.app.figures`. Used by ``train.py`` (which first locks the run directory, :mod:`torch_aitl.app.rundir`). Rows are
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

import json
import os
import signal
import time
from typing import Any, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from ..config import load_config
from ..experiment import build_experiment, build_world, run_batched
from .checkpoints import RESUME_OVERRIDABLE, override_key, resume_state
from .figures import FigureDrawer
from .job import Job
from .resources import check_memory
from .setup_progress import SetupProgress, teaching_estimate

__all__ = ["Interrupted", "SetupInterrupted", "Signals", "run", "run_many"]


class Interrupted(Exception):
    """Raised inside the run loop by SIGINT/SIGTERM so that logs and a checkpoint get written."""


class SetupInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM during a run's set-up, before its first checkpoint (``signum``: which); an
    interrupt, so that no ``except Exception`` on the way takes it for a failure."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Signals:
    """SIGINT and SIGTERM through a run, by phase: during set-up they stop it at once
    (:class:`SetupInterrupted`); in the teaching loop (``phase = "loop"``) after the current step,
    with a checkpoint (:attr:`stop`); while the outputs are written (``phase = "finish"``) they
    are noted and the writing completes, so that repeated signals never leave a half-written run."""

    def __init__(self) -> None:
        self.phase = "setup"
        self.stop: int | None = None  # the first signal of the loop

    def __enter__(self) -> "Signals":
        self._old = {s: signal.signal(s, self._on) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)

    def _on(self, signum, frame) -> None:
        if self.phase == "setup":
            raise SetupInterrupted(signum)
        if self.phase == "loop" and self.stop is None:
            self.stop = signum  # deferred: the step in progress finishes and is logged first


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
    """:func:`run_many`'s checks: ``("finished", summaries)`` when every config resumes a finished
    run, else ``("run", cfgs, states)`` (a resume's config is the saved one; ``states`` one
    checkpoint per config, or ``None`` for new runs)."""
    if len(cfgs) != len(out_dirs) or not cfgs:
        raise ValueError(f"run_many: expected one run directory per config, got {len(cfgs)} configs and "
                         f"{len(out_dirs)} directories")
    resumed = [bool(c.get("resume")) for c in cfgs]
    if not any(resumed):
        check_memory([load_config(c) for c in cfgs])
        return "run", cfgs, None
    if not all(resumed):
        raise ValueError("run_many: resume every run of a batched program or none")
    per_job = overrides if overrides and not isinstance(overrides[0], str) else [overrides] * len(cfgs)
    states, saved_cfgs, finished = [], [], []
    for cfg, out_dir, ovs in zip(cfgs, out_dirs, per_job):
        state = resume_state(cfg, out_dir, ovs)
        saved = OmegaConf.create(state["config"])
        for key in {override_key(ov) for ov in ovs} & set(RESUME_OVERRIDABLE):  # they take effect
            OmegaConf.update(saved, key, OmegaConf.select(cfg, key), force_add=True)
        if os.path.exists(os.path.join(out_dir, "summary.json")) and int(state["step"]) >= int(saved.steps):
            print(f"resume: the run in {out_dir} already finished ({saved.steps} steps); nothing to do")
            with open(os.path.join(out_dir, "summary.json")) as f:
                finished.append(json.load(f))
        states.append(state)
        saved_cfgs.append(saved)
    if len(finished) == len(cfgs):
        return "finished", finished
    if finished or len({int(st["step"]) for st in states}) > 1 or any(
            not torch.equal(st["rng"]["torch"], states[0]["rng"]["torch"]) for st in states):
        raise ValueError("run_many: runs resumed as one program must have stopped together (same step, same "
                         "generator state); resume them one at a time")
    check_memory([load_config(c) for c in saved_cfgs])
    return "run", saved_cfgs, states


def run_many(cfgs: Sequence[DictConfig], out_dirs: Sequence[str], *, overrides: Sequence[str] = (),
             started: float | None = None, shared: dict | None = None) -> list[dict[str, Any]]:
    """Run several experiments as ONE batched program, each with its own logs in its own directory.

    The experiments share what their configs share (world, target, initial fit:
    :func:`~torch_aitl.experiment.build_experiments`) and step in lockstep
    (:func:`~torch_aitl.experiment.run_batched`); every directory gets exactly what :func:`run`
    alone would write there (the rows are those of the experiment run alone). A signal stops all
    of them after the current step, each with its logs and a checkpoint, so that each can be
    resumed (``resume=<its dir>``, or ``-m resume=<sweep dir>`` for a sweep's). Configs that all
    resume runs which stopped together (one batched program's) resume as one program again;
    ``overrides`` is then one list per config, or one list for all.
    ``shared``: :func:`~torch_aitl.experiment.build_world`'s cache of worlds already built for these
    configs (the launcher's memory check), used instead of building them again.

    Returns:
        one summary per config, as :func:`run`'s (all interrupted, or all finished).
    """
    with Signals() as signals:
        prepared = _prepare(cfgs, out_dirs, overrides)
        if prepared[0] == "finished":
            return prepared[1]
        _, cfgs, states = prepared
        started = time.perf_counter() if started is None else started
        typed = [load_config(c) for c in cfgs]
        drawing = sum(c.logging.figures for c in typed)
        drawer = FigureDrawer(2 * drawing) if drawing else None  # imports matplotlib meanwhile
        try:
            return _run_many(cfgs, typed, out_dirs, states, started, {} if shared is None else shared, drawer,
                             signals)
        finally:
            signals.phase = "finish"
            if drawer is not None:
                drawer.close()


def _run_many(cfgs, typed, out_dirs, states, started, shared: dict, drawer: FigureDrawer | None,
              signals: Signals) -> list[dict[str, Any]]:
    # shared: build_experiment's sharing (the world first: sized before anything else is built)
    with SetupProgress(enabled=all(c.logging.progress for c in typed)) as setup:
        check_memory(typed, [build_world(c, shared=shared) for c in typed])
        if states is not None:
            exps = []
            for c, state in zip(typed, states):
                exp = build_experiment(c, run_ids=state["run_ids"], shared=shared, progress=setup)
                exp.learner.load_state_dict(state["learner"])
                exp.teacher.load_state_dict(state["teacher"])
                exp.teacher.ctx.streams.load_state_dict(state["rng"]["streams"])
                exp.t = int(state["step"])
                exps.append(exp)
            torch.set_rng_state(states[0]["rng"]["torch"])  # one generator: the runs stopped together (_prepare)
        else:
            exps = [build_experiment(c, shared=shared, progress=setup) for c in typed]
        setup("logs")
        jobs = [Job(raw, c, d, e, st, started, drawer)
                for raw, c, d, e, st in zip(cfgs, typed, out_dirs, exps, states or [None] * len(cfgs))]

    bar = None
    if all(c.logging.progress for c in typed):
        from tqdm import tqdm  # not tqdm.auto: its notebook detection imports IPython where installed

        e0 = exps[0]
        desc = f"{e0.teacher.name} x{e0.runs} runs" if len(exps) == 1 else f"{len(exps)} jobs x{e0.runs} runs"
        bar = tqdm(total=max(e.steps for e in exps), initial=e0.t, desc=desc, unit="step")

    def on_step_of(i: int):
        job = jobs[i]

        def on_step(t: int, row: dict) -> None:
            exp = job.exp
            job.log.add(t, row)
            # Checkpoints are written only here, between steps, where learner, teacher and logs agree.
            stop = signals.stop is not None
            if stop or t == exp.steps or (t % job.flush_every == 0 and job.due()):
                job.checkpoint(durable=stop or t == exp.steps, last=t == exp.steps and not stop)
            # The loop reports the experiments of a step in order: after the last one every job
            # stands at step t, the only place where all of them can stop together.
            if i != max(j for j, e in enumerate(exps) if e.steps >= t):
                return
            if t == estimate_at:  # the first steps timed: say so if the rest takes minutes
                line = teaching_estimate(time.perf_counter() - loop_start, t - t0, max(e.steps for e in exps) - t)
                if line is not None:
                    (bar.write if bar is not None else print)(line)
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

    loop_start = time.perf_counter()
    t0 = exps[0].t
    estimate_at = t0 + 3  # the step after which the loop's time estimate is made
    for job in jobs:
        job.loop_start = loop_start
    signals.phase = "loop"
    try:
        if any(e.t < e.steps for e in exps):
            run_batched(exps, [on_step_of(i) for i in range(len(exps))])
        else:  # the last checkpoint was the final step; only the summary and figures were missing
            for job in jobs:
                job.checkpoint(durable=True, last=True)
    except Interrupted:
        pass
    finally:
        signals.phase = "finish"
        if bar is not None:
            bar.close()
    loop_seconds = time.perf_counter() - loop_start
    if signals.stop is not None:
        return [job.interrupted(signals.stop) for job in jobs]
    summaries = []
    for job in jobs:
        job.outcome()
        summaries.append(job.finish(loop_seconds))
    return summaries


