"""Where results go: a long-format ``metrics.csv`` (one row per run and step) and TensorBoard.

Rows arrive one step at a time but are written in blocks (``(n, R, C)`` arrays, one call per
block), which is what makes logging cheap next to the teaching step. :class:`MetricsLog` keeps
every row written so far, the file's byte count and its SHA-256, so that a checkpoint can record
exactly what ``metrics.csv`` must hold, and :func:`format_rows` can rewrite the file byte for
byte from that record (:mod:`torch_aitl.app.runner` verifies logs on resume with them).
"""

from __future__ import annotations

import csv
import hashlib
import io
import os
from itertools import chain
from typing import Mapping, Sequence

import numpy as np
import torch

__all__ = ["ID_COLUMNS", "MetricsLog", "TensorBoardLog", "format_header", "format_rows", "read_metrics",
           "tables_of", "tensorboard_last_step"]

Tensor = torch.Tensor
ID_COLUMNS = ("teacher", "run", "step", "task")
_EOL = "\r\n"  # the csv module's default line ending, kept so files match those of earlier versions


def _csv_field(text: str) -> str:
    return '"' + text.replace('"', '""') + '"' if any(c in text for c in ',"\r\n') else text


def format_header(columns: Sequence[str]) -> str:
    """The header line of ``metrics.csv`` for metric ``columns`` (after :data:`ID_COLUMNS`)."""
    return ",".join(_csv_field(c) for c in (*ID_COLUMNS, *columns)) + _EOL


def format_rows(teacher: str, run_ids: Sequence[int], steps: np.ndarray, tasks: np.ndarray, values: np.ndarray) -> str:
    """The ``metrics.csv`` lines of a block: ``steps (n,)``, ``tasks (n, R)``, ``values (n, R, C)``.

    One line per (step, run), step-major; floats as ``%.10g`` (``nan`` for a missing value).
    """
    n, R = tasks.shape
    C = values.shape[2]
    line = _csv_field(teacher).replace("%", "%%") + ",%d,%d,%d" + ",%.10g" * C + _EOL
    cells = np.empty((n, R, 3 + C), dtype=object)
    cells[..., 0] = np.asarray(run_ids)[None, :]
    cells[..., 1] = np.asarray(steps)[:, None]
    cells[..., 2] = tasks
    cells[..., 3:] = values
    # One C-level formatting pass over the whole block instead of a csv.writer call per row.
    return (line * (n * R)) % tuple(cells.reshape(-1).tolist())


class MetricsLog:
    """Every logged row of one experiment: ``metrics.csv`` on disk and the same rows in memory.

    Args:
        path: the CSV file.
        teacher, run_ids, columns: the identity columns and the metric columns, in order.
        restore: ``(steps (N,), tasks (N, R), values (N, R, C))`` already in the file (resume),
            whose text is exactly the file's first bytes; ``None`` starts a new file.
    """

    def __init__(self, path: str, teacher: str, run_ids: Sequence[int], columns: Sequence[str], *,
                 restore: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        self.path, self.teacher, self.run_ids, self.columns = path, teacher, list(run_ids), list(columns)
        R, C = len(self.run_ids), len(self.columns)
        self._steps = [np.zeros(0, dtype=np.int64)]
        self._tasks = [np.zeros((0, R), dtype=np.int64)]
        self._values = [np.zeros((0, R, C))]
        self._pending: list[tuple[int, Mapping[str, Tensor]]] = []
        self._hash = hashlib.sha256()
        text = format_header(self.columns)
        if restore is not None:
            steps, tasks, values = restore
            self._steps.append(np.asarray(steps, dtype=np.int64))
            self._tasks.append(np.asarray(tasks, dtype=np.int64))
            self._values.append(np.asarray(values, dtype=np.float64))
            text += format_rows(teacher, self.run_ids, steps, tasks, values)
        data = text.encode()
        self._hash.update(data)
        self.bytes = len(data)
        if restore is None:
            self._file = open(path, "wb")
            self._file.write(data)
        else:
            self._file = open(path, "ab")

    def add(self, step: int, row: Mapping[str, Tensor]) -> None:
        """Buffer one step: ``row[name]`` is ``(R,)`` (a column missing from ``row`` is written as NaN)."""
        self._pending.append((step, row))

    def write_pending(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Write the buffered steps as one block; returns it as ``(steps, tasks, values)`` (or ``None``)."""
        if not self._pending:
            return None
        rows, self._pending = self._pending, []
        R = len(self.run_ids)
        steps = np.array([t for t, _ in rows], dtype=np.int64)
        tasks = torch.stack([r["task"] for _, r in rows]).cpu().numpy().astype(np.int64)
        nan = torch.full((R,), float("nan"), dtype=torch.float64, device=rows[0][1]["task"].device)
        values = torch.stack([torch.stack([r[c].detach().double() if c in r else nan for _, r in rows])
                              for c in self.columns], -1).cpu().numpy()  # (n, R, C)
        data = format_rows(self.teacher, self.run_ids, steps, tasks, values).encode()
        self._file.write(data)
        self._hash.update(data)
        self.bytes += len(data)
        self._steps.append(steps)
        self._tasks.append(tasks)
        self._values.append(values)
        return steps, tasks, values

    def sync(self, *, durable: bool = False) -> None:
        """Hand the written rows to the OS (they then survive the process being killed); with
        ``durable=True`` also to the disk (``fsync``: they survive the machine going down)."""
        self._file.flush()
        if durable:
            os.fsync(self._file.fileno())

    def record(self) -> dict:
        """What a checkpoint stores: the rows (as tensors), their count, the file's size and SHA-256."""
        steps, tasks, values = self.arrays()
        return {"steps": torch.from_numpy(steps), "tasks": torch.from_numpy(tasks), "values": torch.from_numpy(values),
                "columns": list(self.columns), "rows": int(tasks.size), "bytes": int(self.bytes),
                "sha256": self._hash.copy().hexdigest()}

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every row written so far: ``steps (N,)``, ``tasks (N, R)``, ``values (N, R, C)``."""
        if len(self._steps) > 2:  # keep one block, so a checkpoint does not re-concatenate the history
            self._steps = [np.concatenate(self._steps)]
            self._tasks = [np.concatenate(self._tasks)]
            self._values = [np.concatenate(self._values)]
        return np.concatenate(self._steps), np.concatenate(self._tasks), np.concatenate(self._values)

    def tables(self) -> dict[str, dict[str, np.ndarray]]:
        """The rows as :func:`read_metrics` would read them back from the file."""
        steps, tasks, values = self.arrays()
        return tables_of(self.teacher, self.run_ids, self.columns, steps, tasks, values)

    def close(self) -> None:
        """Close the file, and remember what it holds (:func:`read_metrics` then reads these rows
        back from memory, as long as the file's bytes are still the ones written)."""
        if not self._file.closed:
            self._file.close()
            _remember(self)


#: The last few files :class:`MetricsLog` closed: ``realpath -> (bytes, sha256, teacher, run_ids,
#: columns, steps, tasks, values)``. A sweep's report reads its jobs' files back in the process
#: that wrote them; parsing each 1.4 MB file again was most of the report's reading.
_WRITTEN: dict[str, tuple] = {}
_WRITTEN_MAX = 16


def _remember(log: MetricsLog) -> None:
    steps, tasks, values = log.arrays()
    key = os.path.realpath(log.path)
    _WRITTEN.pop(key, None)
    _WRITTEN[key] = (log.bytes, log._hash.copy().digest(), log.teacher, list(log.run_ids), list(log.columns),
                     steps, tasks, values)
    while len(_WRITTEN) > _WRITTEN_MAX:
        _WRITTEN.pop(next(iter(_WRITTEN)))


class _WrittenTable(Mapping):
    """A :func:`read_metrics` table from rows in memory: each metric column is rounded as
    ``metrics.csv`` writes it (:func:`_as_written`, about 1 µs a value) when first looked up."""

    def __init__(self, raw: dict[str, np.ndarray], exact: Sequence[str]) -> None:
        self._raw, self._done = raw, {c: v for c, v in raw.items() if c in exact}  # integers: as written

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._done:
            self._done[key] = _as_written(self._raw[key])
        return self._done[key]

    def __contains__(self, key: object) -> bool:
        return key in self._raw

    def __iter__(self):
        return iter(self._raw)

    def __len__(self) -> int:
        return len(self._raw)


def _as_written(a: np.ndarray) -> np.ndarray:
    """``a`` as ``metrics.csv`` holds it: every value through ``%.10g`` and back, as reading the file gives."""
    flat = a.ravel().tolist()
    text = ("%.10g," * len(flat)) % tuple(flat)
    return np.fromiter(map(float, text.split(",")[:-1]), dtype=np.float64, count=len(flat)).reshape(a.shape)


def _read_remembered(path: str, data: bytes, columns: Sequence[str] | None) -> dict[str, dict[str, np.ndarray]] | None:
    """:func:`read_metrics` from the rows this process wrote to ``path``, if ``data`` (the file's
    bytes) is exactly what it wrote: the same tables as parsing it, ``None`` otherwise."""
    entry = _WRITTEN.get(os.path.realpath(path))
    if entry is None:
        return None
    size, digest, teacher, run_ids, names, steps, tasks, values = entry
    if len(data) != size or hashlib.sha256(data).digest() != digest:
        return None
    if len(steps) == 0 or len(set(steps.tolist())) != len(steps) or len(set(run_ids)) != len(run_ids):
        return None  # not one row per (step, run): let the parser say what the file holds
    if not np.all(np.diff(steps) > 0):
        order = np.argsort(steps, kind="stable")
        steps, tasks, values = steps[order], tasks[order], values[order]
    keep = [j for j, c in enumerate(names) if columns is None or c in columns]
    table = tables_of(teacher, run_ids, [names[j] for j in keep], steps, tasks, values[..., keep])[teacher]
    if columns is not None:
        table = {c: v for c, v in table.items() if c in columns}
    return {teacher: _WrittenTable(table, exact=ID_COLUMNS)}


def tables_of(teacher: str, run_ids: Sequence[int], columns: Sequence[str], steps: np.ndarray, tasks: np.ndarray,
              values: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """``{teacher: {column: (T + 1, R) array}}`` from rows ``(N, R)``, runs in ascending id as in the file."""
    order = np.argsort(np.asarray(run_ids), kind="stable")
    table = {"run": np.broadcast_to(np.asarray(run_ids, dtype=np.float64)[order], tasks.shape).copy(),
             "step": np.broadcast_to(steps.astype(np.float64)[:, None], tasks.shape).copy(),
             "task": tasks[:, order].astype(np.float64)}
    for j, c in enumerate(columns):
        table[c] = values[:, order, j]
    return {teacher: table}


def read_metrics(path: str, columns: Sequence[str] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Read a ``metrics.csv`` back: ``{teacher: {column: (T + 1, R) array}}`` (rows ordered by step, run).

    ``columns``: only these columns (of ``run``, ``step``, ``task`` and the metrics; those the file
    lacks are left out). A file this process wrote (:class:`MetricsLog`) and nobody changed since
    (its bytes checked against the SHA-256 of what was written) is read from the rows in memory,
    giving the same values (each table then a read-only mapping that rounds a column as the file
    holds it when first looked up).

    Raises:
        ValueError: naming the file and line of a row that is cut short or not numeric.
    """
    with open(path, "rb") as f:
        data = f.read()
    remembered = _read_remembered(path, data, columns)
    if remembered is not None:
        return remembered
    tables = _read_text(path, data.decode())
    if columns is not None:
        tables = {t: {c: v for c, v in tab.items() if c in columns} for t, tab in tables.items()}
    return tables


def _read_text(path: str, text: str) -> dict[str, dict[str, np.ndarray]]:
    fast = _read_plain(text)
    if fast is not None:
        return fast
    with io.StringIO(text, newline="") as f:
        reader = csv.reader(f)
        columns = next(reader, None)
        if not columns or columns[: len(ID_COLUMNS)] != list(ID_COLUMNS):
            raise ValueError(f"{path}: expected a header starting {','.join(ID_COLUMNS)}, got {columns}")
        rows = []
        for line, r in enumerate(reader, start=2):
            if len(r) != len(columns):
                raise ValueError(f"{path}: line {line} has {len(r)} fields, expected {len(columns)} (a cut or blank line?)")
            try:
                rows.append((r[0], int(r[1]), int(r[2]), [float(v) for v in r[3:]]))
            except ValueError as err:
                raise ValueError(f"{path}: line {line} is not numeric ({err})") from None
    out: dict[str, dict[str, np.ndarray]] = {}
    for teacher in sorted({r[0] for r in rows}):
        sub = [r for r in rows if r[0] == teacher]
        steps = sorted({r[2] for r in sub})
        runs = sorted({r[1] for r in sub})
        si, ri = {s: i for i, s in enumerate(steps)}, {r: i for i, r in enumerate(runs)}
        table = {c: np.full((len(steps), len(runs)), np.nan) for c in columns[1:]}
        for _, run, step, vals in sub:
            i, j = si[step], ri[run]
            table["run"][i, j], table["step"][i, j] = run, step
            for c, v in zip(columns[3:], vals):
                table[c][i, j] = v
        out[teacher] = table
    return out


def _read_plain(text: str) -> dict[str, dict[str, np.ndarray]] | None:
    """:func:`read_metrics` for a file without quotes or stray carriage returns and with every row
    whole and numeric (what this module writes), in one pass of ``str.split`` and array indexing;
    ``None`` for anything else, which the ``csv`` reader then reads (and names the bad line)."""
    if '"' in text or text.count("\r") != text.count("\r\n"):
        return None
    lines = text.replace("\r\n", "\n").split("\n")
    if lines[-1] == "":
        lines.pop()
    columns = lines[0].split(",") if lines else []
    if columns[: len(ID_COLUMNS)] != list(ID_COLUMNS):
        return None
    rows = [line.split(",") for line in lines[1:]]
    width = len(columns)
    if any(len(r) != width for r in rows):
        return None
    try:
        run = np.array([int(r[1]) for r in rows], dtype=np.int64)
        step = np.array([int(r[2]) for r in rows], dtype=np.int64)
        values = np.array(list(map(float, chain.from_iterable(r[3:] for r in rows))), dtype=np.float64)
    except (ValueError, OverflowError):
        return None
    values = values.reshape(len(rows), width - 3)
    names = np.array([r[0] for r in rows], dtype=object)
    out: dict[str, dict[str, np.ndarray]] = {}
    for teacher in sorted(set(names.tolist())):
        sel = names == teacher
        steps, i = np.unique(step[sel], return_inverse=True)
        runs, j = np.unique(run[sel], return_inverse=True)
        table = {}
        for c, v in zip(columns[1:], (run[sel], step[sel], *values[sel].T)):
            t = np.full((len(steps), len(runs)), np.nan)
            t[i, j] = v  # a repeated (step, run): the last row, as the row-by-row reading gives
            table[c] = t
        out[teacher] = table
    return out


class TensorBoardLog:
    """Means over runs as scalars, the chosen tasks as a histogram, figures and the config, written
    by TensorBoard's ``SummaryWriter`` (``torch.utils.tensorboard``).

    ``purge_step``: on resume, the first step this process writes; TensorBoard then ignores what
    earlier processes wrote from that step on.
    """

    def __init__(self, log_dir: str, *, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = log_dir
        # The run flushes at each checkpoint, so that what a checkpoint records is on disk.
        # A queue that holds a block's events: with the default (10) the run waits on the writer's
        # thread at every tenth event (measured: a third of the logging time).
        self.writer = SummaryWriter(log_dir, purge_step=purge_step, max_queue=4096, flush_secs=3600)

    def write_block(self, columns: Sequence[str], steps: np.ndarray, tasks: np.ndarray, values: np.ndarray) -> None:
        """Log a block of rows: ``steps (n,)``, ``tasks (n, R)``, ``values (n, R, C)`` (NaN: not logged).

        Per step: ``metrics/<column>`` (the mean over runs), ``teacher/<delta|beta>_max``,
        ``curriculum/task`` (a histogram of the tasks picked) and ``curriculum/most_picked_task``
        (the smallest on ties); step 0, before any demonstration, has no curriculum.
        """
        present = ~np.isnan(values).all(axis=1)  # (n, C): a column this step did not have is not logged
        means, maxes = values.mean(axis=1), values.max(axis=1)  # (n, C)
        tags = [f"metrics/{k}" for k in columns]
        extra = [(j, f"teacher/{k}_max") for j, k in enumerate(columns) if k in ("delta", "beta")]
        picked = _most_picked(tasks).tolist()
        w = self.writer
        edges = np.asarray(w.default_bins)  # TensorBoard's default histogram buckets
        # Each step's histogram is given only the buckets around its values (one empty bucket on
        # the left, as TensorBoard keeps it): the same histogram as over all ~1500 edges, whose
        # empty buckets TensorBoard drops, without a search over all of them at every step.
        rows = tasks.astype(np.float64)
        lo = np.searchsorted(edges, rows.min(axis=1, initial=np.inf), side="right") - 1 if rows.size else rows
        hi = np.searchsorted(edges, rows.max(axis=1, initial=-np.inf), side="right") - 1 if rows.size else rows
        for i, step in enumerate(steps.tolist()):
            for tag, m, ok in zip(tags, means[i].tolist(), present[i].tolist()):
                if ok:
                    w.add_scalar(tag, m, step)
            for j, tag in extra:
                if present[i, j]:
                    w.add_scalar(tag, float(maxes[i, j]), step)
            if step > 0:
                w.add_histogram("curriculum/task", rows[i], step, bins=edges[lo[i] - 1: hi[i] + 2])
                w.add_scalar("curriculum/most_picked_task", float(picked[i]), step)

    def add_config(self, text: str, hparams: Mapping[str, float | int | str | bool], final: Mapping[str, float]) -> None:
        """The config as text (step 0), and the hparams plugin's session with the ``final`` metrics
        as scalars ``hparam/<name>``, in this run's directory."""
        self.writer.add_text("config", "```\n" + text + "\n```", 0)
        metrics = {f"hparam/{k}": float(v) for k, v in final.items()}
        hp = {k: v for k, v in hparams.items() if v is not None}
        self.writer.add_hparams(hp, metrics, run_name=".")  # "." : this directory, not a new run

    def add_image(self, tag: str, pixels: np.ndarray, step: int) -> None:
        """Log an image: ``pixels (height, width, 3 or 4)`` uint8 (a figure's canvas, as drawn)."""
        self.writer.add_image(tag, pixels, step, dataformats="HWC")

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def _most_picked(tasks: np.ndarray) -> np.ndarray:
    """``(n,)``: each row's most frequent task, the smallest on ties (negative tasks count as 0)."""
    t = np.clip(tasks, 0, None)
    if t.size == 0:
        return np.zeros(len(t), dtype=np.int64)
    counts = np.zeros((len(t), int(t.max()) + 1), dtype=np.int64)
    np.add.at(counts, (np.arange(len(t))[:, None], t), 1)
    return counts.argmax(axis=1)


def tensorboard_last_step(log_dir: str) -> int:
    """The largest step of any summary in ``log_dir``'s event files (-1 if none), honouring purges.

    An event file cut mid-record is read up to the cut.
    """
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    last = -1
    if not os.path.isdir(log_dir):
        return last
    for name in sorted(os.listdir(log_dir)):
        if "tfevents" not in name:
            continue
        for event in EventFileLoader(os.path.join(log_dir, name)).Load():
            if event.HasField("session_log") and event.session_log.status == event.session_log.START:
                last = min(last, event.step - 1)  # a purge: later steps of earlier files no longer count
            elif event.HasField("summary") and event.summary.value:
                last = max(last, event.step)
    return last
