"""Hydra launcher ``hydra/launcher=batched``: a sweep's jobs as one batched program where they can be.

Hydra imports every module of the ``hydra_plugins`` namespace package at start-up, so this one
imports nothing heavy: the work is :func:`torch_aitl.app.launcher.launch` (docs/runs.md, "Sweeps"),
imported when a sweep sets the launcher up.
"""

from dataclasses import dataclass
from typing import Any, Optional, Sequence

from hydra.core.config_store import ConfigStore
from hydra.plugins.launcher import Launcher

__all__ = ["BatchedLauncher", "BatchedLauncherConf"]


@dataclass
class BatchedLauncherConf:
    _target_: str = "hydra_plugins.torch_aitl_launcher.batched_launcher.BatchedLauncher"


ConfigStore.instance().store(group="hydra/launcher", name="batched", node=BatchedLauncherConf, provider="torch_aitl")


class BatchedLauncher(Launcher):
    """Runs the jobs that differ only in teacher, init_tasks, seed or learner settings as one program."""

    def __init__(self) -> None:
        super().__init__()
        self.config: Optional[Any] = None
        self.task_function: Optional[Any] = None
        self.hydra_context: Optional[Any] = None

    def setup(self, *, hydra_context, task_function, config) -> None:
        self.config, self.hydra_context, self.task_function = config, hydra_context, task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int):
        from torch_aitl.app.launcher import launch

        return launch(self, job_overrides, initial_job_idx)
