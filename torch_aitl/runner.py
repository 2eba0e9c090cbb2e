"""Run a configured experiment with its logs: ``metrics.csv``, TensorBoard, figures, checkpoints.

Used by ``train.py``. Logs are flushed every ``logging.flush_every`` steps and a checkpoint is
written atomically (write, then rename) at the same time; Ctrl-C or SIGTERM lets the current step
finish, flushes everything, writes a last checkpoint and exits cleanly. ``resume=<run dir>`` continues from the checkpoint:
every random number is pre-drawn from per-run streams, so the resumed metrics equal those of an
uninterrupted run row for row.
"""

from __future__ import annotations

import json
import os
import signal
import time
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from .experiment import Experiment, build_experiment
from .records import MetricsCSV, TensorBoardLog

CHECKPOINT = "checkpoint.pt"


class Interrupted(Exception):
    """Raised inside the run loop by SIGINT/SIGTERM so that logs and a checkpoint get written."""


def save_checkpoint(path: str, exp: Experiment, cfg_yaml: str) -> None:
    """Atomically write the run's state (tensors, ints and strings only: loads with ``weights_only=True``)."""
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
        "format": 1,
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
    if not isinstance(state, dict) or state.get("format") != 1:
        raise ValueError(f"resume: {path} is not a torch-aitl checkpoint (format 1)")
    return state


def _hparams(cfg: DictConfig) -> dict[str, Any]:
    flat = {}
    for key in ("steps", "runs", "seed", "env.gamma", "learner.eta", "learner.schedule", "learner.radius",
                "teacher.name", "expert.kind", "expert.scale", "env.name", "reward.name"):
        v = OmegaConf.select(cfg, key)
        flat[key] = v if isinstance(v, (int, float, str, bool)) else str(v)
    flat["init_tasks"] = str(list(cfg.get("init_tasks", [])))
    return flat


def run(cfg: DictConfig, out_dir: str) -> dict[str, Any]:
    """Run (or resume) the experiment of ``cfg`` and write its logs to ``out_dir``; returns the summary."""
    resume_dir = cfg.get("resume")
    start_step = 0
    if resume_dir:
        out_dir = str(resume_dir)
        state = load_checkpoint(os.path.join(out_dir, CHECKPOINT))
        cfg = OmegaConf.create(state["config"])
        exp = build_experiment(cfg, run_ids=state["run_ids"])
        exp.learner.load_state_dict(state["learner"])
        exp.teacher.load_state_dict(state["teacher"])
        exp.teacher.ctx.streams.load_state_dict(state["rng"]["streams"])
        torch.set_rng_state(state["rng"]["torch"])
        exp.t = start_step = int(state["step"])
    else:
        exp = build_experiment(cfg)
    os.makedirs(out_dir, exist_ok=True)
    cfg_yaml = OmegaConf.to_yaml(cfg)
    log_cfg = cfg.get("logging", {}) or {}
    flush_every = max(1, int(log_cfg.get("flush_every", 10)))
    csv_log = MetricsCSV(os.path.join(out_dir, "metrics.csv"), exp.teacher.name, exp.run_ids, exp.columns,
                         resume_from=start_step + 1 if resume_dir else None)
    tb = TensorBoardLog(os.path.join(out_dir, "tb"), purge_step=start_step + 1 if resume_dir else None) \
        if log_cfg.get("tensorboard", True) else None
    ckpt_path = os.path.join(out_dir, CHECKPOINT)

    bar = None
    if log_cfg.get("progress", True):
        from tqdm.auto import tqdm

        bar = tqdm(total=exp.steps, initial=start_step, desc=f"{exp.teacher.name} x{exp.runs} runs", unit="step")

    def flush():
        csv_log.flush()
        if tb is not None:
            tb.flush()

    stop: dict[str, str] = {}

    def on_step(t: int, row: dict) -> None:
        csv_log.write(t, row)
        if tb is not None:
            tb.write(t, row)
        if bar is not None and t > 0:
            bar.update(1)
            bar.set_postfix(lambda_dist=f"{float(row['lambda_dist'].mean()):.3g}")
        # Checkpoints are written only here, between steps, where learner, teacher and logs agree.
        if t % flush_every == 0 or stop or t == exp.steps:
            flush()
            save_checkpoint(ckpt_path, exp, cfg_yaml)
        if stop:
            raise Interrupted(stop["signal"])

    def on_signal(signum, frame):
        # Deferred: the step in progress finishes and is logged before the run stops.
        stop["signal"] = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.perf_counter()
    interrupted = None
    try:
        exp.run(on_step)
    except Interrupted as err:
        interrupted = str(err)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        flush()
        if bar is not None:
            bar.close()
    if interrupted:
        csv_log.close()
        if tb is not None:
            tb.close()
        print(f"interrupted ({interrupted}) at step {exp.t}/{exp.steps}; logs flushed, checkpoint written. "
              f"Continue with: python train.py resume={out_dir}")
        return {"interrupted": True, "step": exp.t}

    summary = {"teacher": exp.teacher.name, "runs": exp.runs, "steps": exp.steps,
               "seconds": time.perf_counter() - t0, **exp.summary()}
    csv_log.close()
    if log_cfg.get("figures", True):
        _figures(out_dir, exp, tb)
    if tb is not None:
        tb.add_config(cfg_yaml, _hparams(cfg), {k: v for k, v in summary.items() if isinstance(v, float)})
        tb.close()
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


def _figures(out_dir: str, exp: Experiment, tb: TensorBoardLog | None) -> None:
    import matplotlib.pyplot as plt

    from .plots import convergence_figure, curriculum_figure
    from .records import read_metrics

    tables = read_metrics(os.path.join(out_dir, "metrics.csv"))
    p = exp.probes
    fig = convergence_figure(tables, mu_tasks=p.mu_tasks, features=tuple(p.feature_gaps))
    fig.savefig(os.path.join(out_dir, "convergence.png"), dpi=110)
    init = "".join(f"T{k}" for k in exp.init_tasks) or "none"
    fig2 = curriculum_figure({f"{k}, initial skills {init}": v["task"] for k, v in tables.items()},
                             num_tasks=exp.world.num_tasks)
    fig2.savefig(os.path.join(out_dir, "curriculum.png"), dpi=110)
    if tb is not None:
        tb.add_figure("figures/convergence", fig, exp.t)
        tb.add_figure("figures/curriculum", fig2, exp.t)
    plt.close(fig)
    plt.close(fig2)

