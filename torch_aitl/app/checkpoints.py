"""Checkpoints and the checks of a resume: what a run directory must hold to be continued exactly.

A checkpoint (``checkpoint.pt``, written atomically, loadable with ``weights_only=True``) holds
the learner's, the teacher's and the random streams' state, the config, and what the logs held
when it was written: every row, their count, the byte size and SHA-256 of ``metrics.csv`` and
TensorBoard's last step. :func:`resume_state` loads one for ``resume=<dir>`` and refuses
overrides that would change the saved run; :func:`verify_metrics` makes ``metrics.csv`` match it.
"""

from __future__ import annotations

import hashlib
import io
import os
from typing import Any, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from ..experiment import Experiment
from .records import format_header, format_rows

__all__ = ["CHECKPOINT", "FORMAT", "RESUME_OVERRIDABLE", "save_checkpoint", "load_checkpoint", "override_key",
           "resume_conflicts", "verify_metrics", "resume_state"]

CHECKPOINT = "checkpoint.pt"
FORMAT = 2  # 2: the checkpoint records the logs (rows, size, digest, TensorBoard step)
# Keys a resume may change: they change how the run is logged, never what it computes.
RESUME_OVERRIDABLE = ("logging.progress", "logging.figures", "logging.flush_every", "logging.flush_seconds", "threads")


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
    buf = io.BytesIO()
    torch.save(state, buf)  # in memory first: a failed write is then the file system's OSError (ENOSPC, EROFS)
    tmp = path + ".tmp"
    try:
        with open(tmp, "wb") as f:
            f.write(buf.getbuffer())
        os.replace(tmp, path)
    except OSError as err:
        if os.path.lexists(tmp):
            os.remove(tmp)  # the last good checkpoint stays; no partial file is left
        raise OSError(err.errno, err.strerror or str(err), path) from err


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




def override_key(override: str) -> str | None:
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
        key = override_key(ov)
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


def verify_metrics(path: str, log: dict, teacher: str, run_ids: list[int], ckpt: str) -> tuple[tuple, str | None]:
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
        try:
            with open(tmp, "wb") as f:
                f.write(expected)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as err:
            if os.path.lexists(tmp):
                os.remove(tmp)
            raise OSError(err.errno, err.strerror or str(err), path) from err
    return (steps, tasks, values), note


def resume_state(cfg: DictConfig, out_dir: str, overrides: Sequence[str]) -> dict:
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
