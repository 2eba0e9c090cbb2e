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
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from . import STARTED
from .rundir import RunDirLocked, lock_run_dir, write_job_config

__all__ = ["BATCHABLE", "JobSpec", "run_jobs", "batch_key", "launch"]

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
    from .runner import run, run_many

    locks = []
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
        try:
            torch.set_num_threads(int(specs[0].cfg.threads))
            if len(specs) == 1:
                spec = specs[0]
                if not spec.cfg.get("resume"):
                    check_memory(spec.cfg)  # also in run(); here so that a refused run leaves no .hydra/ behind
                    write_job_config(spec.out_dir, spec.cfg, spec.hydra_cfg)
                summaries = [run(spec.cfg, spec.out_dir, overrides=spec.overrides, started=started)]
            else:
                check_memory([s.cfg for s in specs])
                for spec in specs:
                    write_job_config(spec.out_dir, spec.cfg, spec.hydra_cfg)
                summaries = run_many([s.cfg for s in specs], [s.out_dir for s in specs], started=started,
                                     shared=worlds)
        except (ConfigError, ValueError) as err:
            _fail(2, f"error: {err}")
        except Exception:  # noqa: BLE001 - a sweep must stop here, not go on to the next job
            traceback.print_exc()
            _fail(1, f"error: the run failed; outputs so far: {', '.join(s.out_dir for s in specs)}")
        interrupted = [s for s in summaries if s.get("interrupted")]
        for spec, summary in zip(specs, summaries):
            if summary.get("interrupted"):
                print(f"outputs: {spec.out_dir} (interrupted at step {summary['step']}/{summary['steps']})")
            else:
                print(f"outputs: {spec.out_dir}")
        if interrupted:
            sys.exit(128 + interrupted[0]["signal_number"])
        return summaries
    finally:
        for lock in locks:
            lock.release()


# ----------------------------------------------------------------------------- the launcher


def batch_key(task_cfg: DictConfig) -> str | None:
    """What a job must share with others to run in one batched program (``None``: it runs alone).

    Everything but :data:`BATCHABLE`; a resume always runs alone (it continues one saved run).
    """
    if task_cfg.get("resume"):
        return None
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
    Path(str(config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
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
    return returns
