"""One process per run directory: an OS-level lock, and run directories that cannot collide.

:func:`lock_run_dir` takes an exclusive ``fcntl.flock`` on ``<run dir>/.lock`` before anything
else is written there. The kernel drops the lock when the process ends, however it ends (even
SIGKILL), so a stale lock never blocks a resume. The file keeps the holder's pid, so a second
process can say who holds it.

The resolvers registered by :func:`register_resolvers` serve ``conf/config.yaml``'s ``hydra:``
block: ``${aitl_pid:}`` (this process's id, so two runs started in the same microsecond still
differ) and ``${aitl_run_dir:${resume},<default>}`` (a resumed run writes into its own
directory, never into a fresh ``outputs/<date>/...``).
"""

from __future__ import annotations

import fcntl
import os

from omegaconf import OmegaConf

__all__ = ["LOCK_FILE", "RunDirLocked", "RunLock", "lock_run_dir", "register_resolvers", "write_job_config"]

LOCK_FILE = ".lock"


class RunDirLocked(RuntimeError):
    """Another live process holds the run directory."""


class RunLock:
    """An exclusive lock on a run directory, held until :meth:`release` or the process ends."""

    def __init__(self, run_dir: str, fd: int) -> None:
        self.run_dir, self._fd = run_dir, fd

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = -1


def lock_run_dir(run_dir: str) -> RunLock:
    """Create ``run_dir`` if needed and lock it for this process.

    Raises:
        RunDirLocked: naming the directory and the pid of the process that holds it.
    """
    os.makedirs(run_dir, exist_ok=True)
    path = os.path.join(run_dir, LOCK_FILE)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
        finally:
            os.close(fd)
        raise RunDirLocked(f"run directory {run_dir} is in use by another process (pid {holder}); "
                           "wait for it to finish or choose another hydra.run.dir") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return RunLock(run_dir, fd)


def write_job_config(run_dir: str, cfg, hydra_cfg) -> None:
    """Write ``.hydra/config.yaml``, ``hydra.yaml`` and ``overrides.yaml`` as Hydra would.

    ``conf/config.yaml`` turns Hydra's own copy off (``hydra.output_subdir: null``) because Hydra
    writes it before the task starts, that is before the lock; ``train.py`` calls this once it
    holds the lock and the config is valid (a resume keeps the files of the run it continues).
    """
    out = os.path.join(run_dir, ".hydra")
    os.makedirs(out, exist_ok=True)
    OmegaConf.save(cfg, os.path.join(out, "config.yaml"), resolve=False)
    OmegaConf.save(OmegaConf.create({"hydra": hydra_cfg}), os.path.join(out, "hydra.yaml"), resolve=False)
    OmegaConf.save(OmegaConf.create(list(hydra_cfg.overrides.task)), os.path.join(out, "overrides.yaml"))


def _run_dir(resume, default: str) -> str:
    return str(resume) if resume not in (None, "", "None", "null") else default


def register_resolvers() -> None:
    """Register ``aitl_pid`` and ``aitl_run_dir`` with OmegaConf (idempotent)."""
    OmegaConf.register_new_resolver("aitl_pid", lambda: os.getpid(), use_cache=True, replace=True)
    OmegaConf.register_new_resolver("aitl_run_dir", _run_dir, replace=True)
