"""One experiment of a run and its logs: ``metrics.csv``, TensorBoard, checkpoints and ``summary.json``.

A :class:`Job` is built for each experiment of a (batched) run. On resume it first makes its
logs match the checkpoint (:func:`~torch_aitl.app.checkpoints.verify_metrics`, TensorBoard steps
the checkpoint has but the event files lost written again). During the loop it buffers rows and
writes them in blocks with a checkpoint (:meth:`Job.checkpoint`); at the end it writes the
summary, the figures' images and the config with the hparams session into TensorBoard.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

from ..config import Config
from ..experiment import Experiment
from .checkpoints import CHECKPOINT, save_checkpoint, verify_metrics
from .figures import FigureDrawer
from .records import MetricsLog, TensorBoardLog, tensorboard_last_step

__all__ = ["Job", "hparams", "figure_requests"]


def hparams(c: Config) -> dict[str, Any]:
    """The run's settings shown in TensorBoard's hparams plugin (numbers and strings; ``None`` as ``"None"``)."""
    values = {"steps": c.steps, "runs": c.runs, "seed": c.seed, "env.gamma": getattr(c.env, "gamma", None),
              "learner.eta": c.learner.eta, "learner.schedule": c.learner.schedule, "learner.radius": c.learner.radius,
              "teacher.name": c.teacher.name, "expert.kind": c.expert.kind, "expert.scale": c.expert.scale,
              "env.name": c.env.name, "reward.name": c.reward.name}
    flat = {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in values.items()}
    flat["init_tasks"] = str(list(c.init_tasks))
    return flat


class Job:
    """One experiment of a (batched) run and its logs: ``metrics.csv``, TensorBoard, checkpoints."""

    def __init__(self, cfg: DictConfig, c: Config, out_dir: str, exp: Experiment, state: dict | None,
                 started: float, drawer: FigureDrawer | None = None) -> None:
        """``cfg``: the config as composed (its YAML is saved with every checkpoint and shown in
        TensorBoard); ``c``: the same, typed (every setting is read from it); ``drawer``: draws the
        figures (``logging.figures``; ``None`` draws them in this process)."""
        self.c, self.out_dir, self.exp, self.started = c, out_dir, exp, started
        self.drawer = drawer
        self.drawing: Callable[[], list] | None = None  # once the figures are started: waits for them
        os.makedirs(out_dir, exist_ok=True)
        self.cfg_yaml = OmegaConf.to_yaml(cfg)
        self.flush_every = max(1, c.logging.flush_every)
        self.flush_seconds = c.logging.flush_seconds
        self.flushed_at = -math.inf  # perf_counter() of the last block: the first block is step 0's
        self.figures = c.logging.figures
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
            restore, note = verify_metrics(self.csv_path, state["log"], exp.teacher.name, exp.run_ids, self.ckpt_path)
            notes += [note] if note else []
        self.log = MetricsLog(self.csv_path, exp.teacher.name, exp.run_ids, exp.columns, restore=restore)

        self.tb = None
        if c.logging.tensorboard:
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

    def checkpoint(self, *, durable: bool, last: bool = False) -> None:
        """Write the buffered rows, sync the logs, then record them in a checkpoint.

        Periodic checkpoints skip fsync: they carry the rows themselves, so a resume rewrites a
        metrics.csv that lost its tail. The last one (end or signal) is made durable. ``last``: the
        finished run's last checkpoint; its figures start drawing (in the drawer's worker) as soon
        as the rows are in, while TensorBoard and the checkpoint are written.
        """
        exp, log, tb = self.exp, self.log, self.tb
        block = log.write_pending()
        log.sync(durable=durable)
        if last and self.figures:
            self.start_figures()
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
        sweep = os.path.dirname(os.path.abspath(self.out_dir))
        how = (f"-m resume={sweep} (every unfinished job of the sweep)"
               if os.path.exists(os.path.join(sweep, "multirun.yaml")) else f"resume={self.out_dir}")
        print(f"interrupted ({name}) at step {exp.t}/{exp.steps}; logs written, checkpoint at step {exp.t}. "
              f"Continue with: python train.py {how}")
        return {"interrupted": True, "signal": name, "signal_number": int(signum), "step": exp.t,
                "steps": exp.steps, "out_dir": self.out_dir}

    def start_figures(self) -> None:
        """Start drawing the figures of the finished run (once); :meth:`finish` waits for them."""
        if self.drawing is None:
            requests = figure_requests(self.out_dir, self.exp, self.log)
            if self.tb is not None:  # the drawer logs each figure's pixels as a TensorBoard image
                for r in requests:
                    r["tensorboard"] = {"log_dir": self.tb.log_dir, "tag": f"figures/{r['kind']}", "step": self.exp.t}
            drawer = self.drawer if self.drawer is not None else FigureDrawer(worker=False)
            self.drawing = drawer.submit(requests)

    def outcome(self) -> None:
        """The output policy's quality (:meth:`Experiment.summary`), for :meth:`finish`."""
        exp = self.exp
        self.summary: dict[str, Any] = {"teacher": exp.teacher.name, "runs": exp.runs, "steps": exp.steps,
                                        "finished": True}
        self.summary.update(exp.summary())

    def finish(self, loop_seconds: float) -> dict[str, Any]:
        """The figures (waited for) with their images in TensorBoard, TensorBoard's config, and ``summary.json``."""
        summary = self.summary
        self.log.close()
        if self.figures:
            self.start_figures()  # a no-op: the last checkpoint started them (kept so that a finish never skips them)
            self.drawing()  # the PNG files and their TensorBoard images are written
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
            self.tb.add_config(self.cfg_yaml, hparams(self.c), {k: v for k, v in summary.items() if isinstance(v, float)})
            self.tb.close()
        with open(os.path.join(self.out_dir, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        return summary


def figure_requests(out_dir: str, exp: Experiment, log: MetricsLog) -> list[dict[str, Any]]:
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
