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
import shutil
from pathlib import Path

from omegaconf import OmegaConf

__all__ = ["LOCK_FILE", "RunDirLocked", "RunLock", "lock_run_dir", "register_resolvers", "write_job_config",
           "previous_outputs", "claim_run_dir", "hold_output_dir", "cannot_write", "remove_unused_sweep_dir"]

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


def cannot_write(err: OSError) -> str:
    """One line for an output that could not be written (a full disk, a read-only directory)."""
    where = err.filename or "the outputs"
    return f"cannot write {where}: {err.strerror or err}"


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


def previous_outputs(run_dir: str) -> list[str]:
    """The names in ``run_dir`` other than its lock: what an earlier run (or anything else) left there."""
    if not os.path.isdir(run_dir):
        return []
    return sorted(n for n in os.listdir(run_dir) if n != LOCK_FILE)


def claim_run_dir(run_dir: str, *, overwrite: bool, what: str = "a run", resume_hint: bool = True) -> None:
    """Make ``run_dir`` (locked by this process) an empty directory for a new run.

    A directory that holds anything but its lock is refused (``ValueError`` naming it and what it
    holds) unless ``overwrite``, in which case its contents are deleted first, completely.
    """
    old = previous_outputs(run_dir)
    if not old:
        return
    if not overwrite:
        shown = ", ".join(old[:4]) + (", ..." if len(old) > 4 else "")
        use = f"use resume={run_dir}, another directory" if resume_hint else "use another directory"
        raise ValueError(f"{run_dir} holds {what} ({shown}); {use}, or overwrite=true to delete it and start again")
    for name in old:
        path = os.path.join(run_dir, name)
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path)
        else:
            os.remove(path)


def hold_output_dir(out_dir: str, cfg, hydra_cfg, *, overwrite: bool, what: str) -> RunLock:
    """For a command that writes one output directory (``aitl-fit``, ``aitl-scot``): lock it,
    refuse it if it holds anything (:func:`claim_run_dir`), write its ``.hydra/``. Exits 3 when
    another process holds it; raises ``ValueError`` (the commands' exit 2) when it is refused."""
    import sys

    try:
        lock = lock_run_dir(out_dir)
    except RunDirLocked as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(3)
    except OSError as err:
        print(f"error: {cannot_write(err)}", file=sys.stderr)
        sys.exit(2)
    try:
        claim_run_dir(out_dir, overwrite=overwrite, what=what, resume_hint=False)
    except ValueError:
        lock.release()
        raise
    write_job_config(out_dir, cfg, hydra_cfg)
    return lock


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


def remove_unused_sweep_dir(sweep_dir: Path) -> None:
    """Remove ``sweep_dir`` if it holds nothing but Hydra's ``multirun.yaml``, and then its parents
    below the working directory that are left empty (``multirun/<date>/``)."""
    if not sweep_dir.is_dir() or {p.name for p in sweep_dir.iterdir()} - {"multirun.yaml"}:
        return
    (sweep_dir / "multirun.yaml").unlink(missing_ok=True)
    sweep_dir.rmdir()
    cwd, d = Path.cwd().resolve(), sweep_dir.resolve().parent
    while d != cwd and cwd in d.parents and not any(d.iterdir()):
        d.rmdir()
        d = d.parent
