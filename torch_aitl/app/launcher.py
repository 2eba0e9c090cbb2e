"""Jobs of ``train.py``: one run, or the jobs of a ``-m`` sweep batched into one program.

:func:`run_jobs` is what ``train.py`` does for its run, and what the ``batched`` Hydra launcher
(``hydra/launcher=batched``, ``hydra_plugins/torch_aitl_launcher``) does for a group of sweep
jobs: lock every run directory, check every config, estimate the memory, write each job's
``.hydra/``, run (:func:`torch_aitl.app.runner.run_many`: the jobs share the world, ``lambda*``, the
initial fit and the process, and step in lockstep), then print where the outputs are and exit
with the status ``train.py`` documents (docs/runs.md).

:func:`launch` is the launcher's body: jobs that differ only in what the batched program can
batch (:data:`BATCHABLE`) run as one program; any other job runs alone, as Hydra's basic
launcher would run it. Each job's directory holds exactly what the job run alone writes.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import signal
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from . import STARTED
from .rundir import RunDirLocked, cannot_write, claim_run_dir, lock_run_dir, remove_unused_sweep_dir, write_job_config

__all__ = ["BATCHABLE", "JobSpec", "headline", "run_jobs", "batch_key", "launch", "resume_sweep_argv", "resume_target"]

log = logging.getLogger(__name__)

#: Top-level config keys in which the jobs of one batched program may differ: each experiment
#: builds its own teacher, learner and run streams; the world and the target are shared by key.
BATCHABLE = ("teacher", "init_tasks", "seed", "learner")


@dataclass
class JobSpec:
    """One job: its task config, run directory, Hydra config (for ``.hydra/``) and overrides."""

    cfg: DictConfig
    out_dir: str
    hydra_cfg: Any
    overrides: list[str]


def _fail(code: int, message: str) -> None:
    print(message, file=sys.stderr)
    sys.exit(code)


def headline(summary: dict) -> str:
    """One line with a finished run's headline numbers (from its ``summary.json``)."""
    parts = [f"{summary.get('teacher')} x{summary.get('runs')} runs, {summary.get('steps')} steps"]
    for key, label in (("final_lambda_dist_mean", "final ||lambda - lambda*||"), ("output_value_gap_mean", "value gap"),
                       ("output_reward_dist_mean", "reward distance")):
        if isinstance(summary.get(key), (int, float)):
            parts.append(f"{label} {summary[key]:.4g}")
    if isinstance(summary.get("wall_seconds"), (int, float)):
        parts.append(f"{summary['wall_seconds']:.1f} s")
    return "done: " + ", ".join(parts)


def _setup_interrupted(specs: Sequence[JobSpec], signum: int) -> None:
    """Exit ``128 + signum`` after a signal during set-up: a new run's directory is emptied of what
    the set-up wrote (no checkpoint yet), so that the same command may use it again."""
    from .checkpoints import CHECKPOINT

    dirs = []
    for spec in specs:
        if not spec.cfg.get("resume") and not os.path.exists(os.path.join(spec.out_dir, CHECKPOINT)):
            claim_run_dir(spec.out_dir, overwrite=True)
        dirs.append(spec.out_dir)
    name = signal.Signals(signum).name
    resumes = [s.out_dir for s in specs if s.cfg.get("resume")]
    sweep = os.path.dirname(os.path.abspath(dirs[0]))
    if resumes:
        what = f"its checkpoint is unchanged; continue with resume={resumes[0]}"
    elif os.path.exists(os.path.join(sweep, "multirun.yaml")):
        what = f"nothing to resume; python train.py -m resume={sweep} runs the sweep's unfinished jobs there"
    else:
        what = f"nothing to resume; the same command with hydra.run.dir={dirs[0]} uses the directory again"
    _fail(128 + signum, f"interrupted ({name}) during set-up, before the first checkpoint, in {', '.join(dirs)}: {what}")


def run_jobs(specs: Sequence[JobSpec], *, started: float | None = None, worlds: dict | None = None) -> list[dict]:
    """Run the jobs as one program (one job: ``train.py``'s run); returns their summaries.

    ``started``: ``time.perf_counter()`` when the process started (summary.json's wall time);
    ``worlds``: the jobs' worlds, if already built (:func:`_fits`).

    Exits (``SystemExit``) with 3 if a run directory is held by another process, 2 for a bad
    config, resume or memory estimate, 1 for any other failure, ``128 + N`` when signal ``N``
    interrupted the run (every job checkpointed first).
    """
    import torch

    from ..config import ConfigError, validate
    from .resources import check_memory
    from .runner import Signals, run, run_many

    locks = []
    with Signals() as signals:  # set-up: a signal stops at once (the loop's own: run_many)
        try:
            try:
                for spec in specs:  # writes nothing: a batch with a bad config leaves no directory behind
                    validate(spec.cfg)
            except ValueError as err:  # ConfigError and the checks that raise ValueError
                _fail(2, f"error: {err}")
            for spec in specs:
                try:
                    locks.append(lock_run_dir(spec.out_dir))  # before anything is written into the directory
                except RunDirLocked as err:
                    _fail(3, f"error: {err}")
                except OSError as err:  # a read-only or missing parent directory
                    _fail(2, f"error: {cannot_write(err)}")
            for spec in specs:  # no output is ever replaced unless overwrite=true says so
                if spec.cfg.get("resume"):
                    if spec.cfg.get("overwrite"):
                        _fail(2, "error: overwrite=true and resume= contradict each other: a resume continues the "
                                 "run in its directory; drop one of them")
                    continue
                try:
                    claim_run_dir(spec.out_dir, overwrite=bool(spec.cfg.get("overwrite")))
                except ValueError as err:
                    _fail(2, f"error: {err}")
            try:
                torch.set_num_threads(int(specs[0].cfg.threads))
                if len(specs) == 1:
                    spec = specs[0]
                    if not spec.cfg.get("resume"):
                        check_memory(spec.cfg)  # also in run(); here so that a refused run leaves no .hydra/ behind
                        write_job_config(spec.out_dir, spec.cfg, spec.hydra_cfg)
                    signals.phase = "finish"  # from here the run's own handling (run_many's)
                    summaries = [run(spec.cfg, spec.out_dir, overrides=spec.overrides, started=started)]
                else:
                    fresh = [s for s in specs if not s.cfg.get("resume")]  # else all resume (launch's groups)
                    if fresh:
                        check_memory([s.cfg for s in fresh])
                    for spec in fresh:
                        write_job_config(spec.out_dir, spec.cfg, spec.hydra_cfg)
                    signals.phase = "finish"
                    summaries = run_many([s.cfg for s in specs], [s.out_dir for s in specs],
                                         overrides=[s.overrides for s in specs], started=started, shared=worlds)
            except (ConfigError, ValueError) as err:
                _fail(2, f"error: {err}")
            except OSError as err:  # a full disk, a read-only directory: the file and the reason
                from .checkpoints import CHECKPOINT

                kept = [s.out_dir for s in specs if os.path.exists(os.path.join(s.out_dir, CHECKPOINT))]
                if not err.filename:
                    err.filename = specs[0].out_dir if len(specs) == 1 else "the run directories"
                _fail(2, f"error: {cannot_write(err)}" + (
                    f"; the last checkpoint is intact: make room, then resume={kept[0]}" if kept else ""))
            except Exception:  # noqa: BLE001 - a sweep must stop here, not go on to the next job
                traceback.print_exc()
                _fail(1, f"error: the run failed; outputs so far: {', '.join(s.out_dir for s in specs)}")
            interrupted = [s for s in summaries if s.get("interrupted")]
            for spec, summary in zip(specs, summaries):
                if summary.get("interrupted"):
                    print(f"outputs: {spec.out_dir} (interrupted at step {summary['step']}/{summary['steps']})")
                else:
                    print(headline(summary))
                    print(f"outputs: {spec.out_dir}")
            if interrupted:
                sys.exit(128 + interrupted[0]["signal_number"])
            return summaries
        except KeyboardInterrupt as err:  # a signal during the set-up (SetupInterrupted) or a plain Ctrl-C
            signals.phase = "finish"  # a further signal does not interrupt the clean-up
            _setup_interrupted(specs, getattr(err, "signum", signal.SIGINT))
        finally:
            for lock in locks:
                lock.release()


# ----------------------------------------------------------------------------- the launcher


def resume_sweep_argv(args: Sequence[str]) -> list[str]:
    """The command line that resumes a sweep: ``-m resume=<sweep dir>`` becomes that sweep's own
    overrides (from its ``multirun.yaml``) with ``hydra.sweep.dir=<sweep dir>`` and
    ``resume=<sweep dir>``, so that Hydra expands the same jobs into the same directories and
    :func:`launch` resumes each unfinished one (:func:`_resume_jobs`). Any other command line is
    returned unchanged; the other overrides given (e.g. ``logging.progress=false``) come last."""
    args = list(args)
    multirun = any(a in ("-m", "--multirun") for a in args)
    resumes = [a for a in args if a.startswith("resume=")]
    if not multirun or len(resumes) != 1:
        return args
    sweep_dir = resumes[0].partition("=")[2]
    saved_path = os.path.join(sweep_dir, "multirun.yaml")
    if "," in sweep_dir or not os.path.isfile(saved_path):
        return args  # resume=D/0,D/1 (a sweep over run directories) or one run: as given
    saved = OmegaConf.load(saved_path).hydra.overrides
    task = [o for o in saved.task if not o.startswith(("resume=", "overwrite="))]
    hydra_ovs = [o for o in saved.hydra if not o.startswith(("hydra.sweep.dir=", "hydra.mode="))]
    rest = [a for a in args if a not in ("-m", "--multirun") and not a.startswith("resume=")]
    return ["-m", *hydra_ovs, *task, f"hydra.sweep.dir={sweep_dir}", f"resume={sweep_dir}", *rest]


def resume_target(resume: str, sweep_dir: str, job_dir: str) -> tuple[str | None, str]:
    """``(resume, run directory)`` of a sweep job whose config says ``resume``: in a resumed sweep
    (``resume`` is the job's own sweep directory) a job with a checkpoint resumes it and a job that
    never reached one runs anew (``None``) in its directory; a job whose ``resume`` is a run
    directory (``-m resume=D/0,D/1``) continues that run in that directory, as ``resume=`` alone does."""
    from .checkpoints import CHECKPOINT

    if os.path.realpath(str(resume)) == os.path.realpath(str(sweep_dir)):
        return (job_dir if os.path.exists(os.path.join(job_dir, CHECKPOINT)) else None), job_dir
    return os.path.abspath(str(resume)), os.path.abspath(str(resume))


def _resume_jobs(sweep_cfgs: Sequence[DictConfig], task_cfgs: Sequence[DictConfig]) -> None:
    """Point each job with a ``resume`` at the run it continues (:func:`resume_target`), in place."""
    for sweep_cfg, task in zip(sweep_cfgs, task_cfgs):
        if not task.get("resume"):
            continue
        sweep_dir = os.path.abspath(str(sweep_cfg.hydra.sweep.dir))
        resume, run_dir = resume_target(task.resume, sweep_dir, os.path.join(sweep_dir, str(sweep_cfg.hydra.sweep.subdir)))
        with read_write(sweep_cfg.hydra.sweep), open_dict(sweep_cfg.hydra.sweep):
            sweep_cfg.hydra.sweep.subdir = run_dir  # absolute: Hydra's job directory is the run's own
        for cfg in (sweep_cfg, task):
            with read_write(cfg), open_dict(cfg):
                cfg.resume = resume


def _resume_key(task_cfg: DictConfig) -> str | None:
    """Resumed jobs run as one program only if they stopped together (one batched program's jobs:
    the same step and generator state) and none has finished; ``None``: the job runs alone."""
    import hashlib

    from .checkpoints import CHECKPOINT, load_checkpoint

    run_dir = str(task_cfg.resume)
    try:
        state = load_checkpoint(os.path.join(run_dir, CHECKPOINT))
    except Exception:  # noqa: BLE001 - the resume itself reports what is wrong with it
        return None
    if os.path.exists(os.path.join(run_dir, "summary.json")):
        return None
    rng = hashlib.sha256(state["rng"]["torch"].numpy().tobytes()).hexdigest()
    return f"resume@{int(state['step'])}:{rng}"


def batch_key(task_cfg: DictConfig) -> str | None:
    """What a job must share with others to run in one batched program (``None``: it runs alone).

    Everything but :data:`BATCHABLE`. A resume continues its saved run: it batches only with
    resumes of runs that stopped together (:func:`_resume_key`), never with new runs.
    """
    if task_cfg.get("resume"):
        stopped = _resume_key(task_cfg)
        if stopped is None:
            return None
        task_cfg = copy.deepcopy(task_cfg)
        with read_write(task_cfg), open_dict(task_cfg):
            task_cfg.resume = stopped
    try:
        plain = OmegaConf.to_container(task_cfg, resolve=True)
    except Exception:  # noqa: BLE001 - an unresolvable config: let the job run alone and report it
        return None
    for key in BATCHABLE:
        plain.pop(key, None)
    return json.dumps(plain, sort_keys=True, default=str)


def _fits(cfgs: Sequence[DictConfig], worlds: dict) -> bool:
    """Whether the batched program's memory estimate fits (jobs that alone fit but together do not
    run one at a time). Worlds that the config alone cannot size (``env=npz``, ``env=gym``) are
    built for it, into ``worlds`` (:func:`~torch_aitl.experiment.build_world`'s cache), which the
    batched program then uses."""
    from ..checks import ConfigError
    from ..experiment import build_world
    from .resources import check_memory, estimate_memory

    try:
        check_memory(list(cfgs))
        if any(estimate_memory(c) is None for c in cfgs):
            check_memory(list(cfgs), [build_world(c, shared=worlds) for c in cfgs])
    except ConfigError:  # a bad config: the batched program refuses the whole group before it runs anything
        return True
    except (ValueError, TypeError, AttributeError):
        worlds.clear()  # each job builds its own when it runs alone
        return False
    return True


def _groups(keys: Sequence[str | None]) -> list[list[int]]:
    """Job indices grouped by equal keys, in the order of each group's first job; ``None`` keys alone."""
    groups: dict[Any, list[int]] = {}
    for i, k in enumerate(keys):
        groups.setdefault(("alone", i) if k is None else k, []).append(i)
    return list(groups.values())


def launch(launcher, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> list:
    """The ``batched`` launcher's ``launch``: Hydra's jobs, batched where they can be."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.core.utils import JobReturn, JobRuntime, JobStatus, configure_log, filter_overrides, run_job, setup_globals

    setup_globals()
    config, ctx, task_function = launcher.config, launcher.hydra_context, launcher.task_function
    configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    sweep_dir = Path(str(config.hydra.sweep.dir))
    sweep_dir.mkdir(parents=True, exist_ok=True)
    log.info(f"Launching {len(job_overrides)} jobs locally (batched where they can be)")

    sweep_cfgs = []
    for idx, overrides in enumerate(job_overrides):
        idx = initial_job_idx + idx
        log.info(f"\t#{idx} : {' '.join(filter_overrides(overrides))}")
        sweep_cfg = ctx.config_loader.load_sweep_config(config, list(overrides))
        with open_dict(sweep_cfg):
            sweep_cfg.hydra.job.id = idx
            sweep_cfg.hydra.job.num = idx
        sweep_cfgs.append(sweep_cfg)

    def task_cfg_of(sweep_cfg: DictConfig) -> DictConfig:
        task = copy.deepcopy(sweep_cfg)
        with read_write(task), open_dict(task):
            del task["hydra"]
        return task

    task_cfgs = [task_cfg_of(c) for c in sweep_cfgs]  # one copy each: the key, the memory check, the job
    _resume_jobs(sweep_cfgs, task_cfgs)

    def key_of(i: int) -> str | None:
        if sweep_cfgs[i].hydra.job.get("chdir"):
            return None  # jobs that change into their own directory cannot share a process's cwd
        return batch_key(task_cfgs[i])

    groups = _groups([key_of(i) for i in range(len(sweep_cfgs))])
    returns: list = [None] * len(sweep_cfgs)
    for group in groups:
        tasks = [task_cfgs[i] for i in group]
        worlds: dict = {}
        if len(group) > 1 and not _fits(tasks, worlds):
            group_runs = [[i] for i in group]
        else:
            group_runs = [group]
        for members in group_runs:
            if len(members) == 1:  # as Hydra's basic launcher runs a job
                i = members[0]
                returns[i] = run_job(hydra_context=ctx, task_function=task_function, config=sweep_cfgs[i],
                                     job_dir_key="hydra.sweep.dir", job_subdir_key="hydra.sweep.subdir")
                configure_log(config.hydra.hydra_logging, config.hydra.verbose)
                continue
            log.info(f"Jobs {', '.join(f'#{initial_job_idx + i}' for i in members)}: one batched program")
            specs, rets = [], []
            for i in members:
                cfg = sweep_cfgs[i]
                HydraConfig.instance().set_config(cfg)
                out_dir = os.path.join(str(OmegaConf.select(cfg, "hydra.sweep.dir")),
                                       str(OmegaConf.select(cfg, "hydra.sweep.subdir")))
                with read_write(cfg.hydra.runtime), open_dict(cfg.hydra.runtime):
                    cfg.hydra.runtime.output_dir = os.path.abspath(out_dir)
                HydraConfig.instance().set_config(cfg)
                ret = JobReturn()
                ret.cfg = task_cfgs[i]  # the task config has no hydra node: the output_dir set above is not in it
                ret.hydra_cfg = copy.deepcopy(HydraConfig.instance().cfg)
                ret.overrides = list(OmegaConf.to_container(cfg.hydra.overrides.task))
                ret.working_dir = os.getcwd()
                specs.append(JobSpec(ret.cfg, cfg.hydra.runtime.output_dir, cfg.hydra, ret.overrides))
                rets.append(ret)
            configure_log(sweep_cfgs[members[0]].hydra.job_logging, config.hydra.verbose)
            for i in members:
                ctx.callbacks.on_job_start(config=sweep_cfgs[i], task_function=task_function)
            # Exits the sweep with the status of a job that did not finish.
            summaries = run_jobs(specs, started=STARTED, worlds=worlds)
            for i, ret, summary in zip(members, rets, summaries):
                ret.return_value, ret.status = summary, JobStatus.COMPLETED
                ret.task_name = JobRuntime.instance().get("name")
                HydraConfig.instance().set_config(sweep_cfgs[i])
                ctx.callbacks.on_job_end(config=sweep_cfgs[i], job_return=ret)
                returns[i] = ret
            configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    remove_unused_sweep_dir(sweep_dir)  # every job wrote elsewhere (-m resume=D/0,D/1)
    return returns
