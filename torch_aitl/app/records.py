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
import struct
import time
from itertools import chain, count
from typing import Mapping, Sequence

import numpy as np
import torch

__all__ = ["ID_COLUMNS", "MetricsLog", "TensorBoardLog", "EventFile", "format_header", "format_rows", "read_metrics",
           "tables_of", "task_histograms", "text_summary", "hparams_summaries", "tensorboard_last_step"]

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


def _default_bins() -> list[float]:
    """TensorBoard's histogram bucket edges (``torch.utils.tensorboard.SummaryWriter.default_bins``):
    ``-1e20 .. -1e-12``, 0, ``1e-12 .. 1e20``, each edge 1.1 times the last."""
    v, edges = 1e-12, []
    while v < 1e20:
        edges.append(v)
        v *= 1.1
    return [-e for e in reversed(edges)] + [0] + edges


_EVENT_FILES = count()  # the last field of an event file's name: unique in this process


class EventFile:
    """One TensorBoard event file in ``log_dir``, written synchronously (no writer thread).

    Named and begun as TensorBoard's own writer does it (``events.out.tfevents.<time>.<host>.
    <pid>.<n>``, a ``file_version`` event first); ``purge_step`` adds the events that tell
    TensorBoard to drop what earlier files logged from that step on (a resume). Records are
    framed by :func:`frame_records`, a whole block in one write. Only TensorBoard's protobuf
    modules are imported (``torch.utils.tensorboard`` imports ``absl`` and TensorBoard's
    summary API: 0.13 s of a 3.5 s run).
    """

    def __init__(self, log_dir: str, *, purge_step: int | None = None) -> None:
        import socket

        from tensorboard.compat.proto.event_pb2 import Event, SessionLog, SourceMetadata

        os.makedirs(log_dir, exist_ok=True)
        name = "events.out.tfevents.%010d.%s.%s.%s" % (time.time(), socket.gethostname(), os.getpid(), next(_EVENT_FILES))
        self.path = os.path.join(log_dir, name)
        self._file = open(self.path, "wb")
        self._event = Event
        self.write([Event(wall_time=time.time(), file_version="brain.Event:2",
                          source_metadata=SourceMetadata(writer="torch_aitl.app.records"))])
        if purge_step is not None:
            self.write([Event(step=purge_step, file_version="brain.Event:2"),
                        Event(step=purge_step, session_log=SessionLog(status=SessionLog.START))])
        self.flush()

    def write(self, events: Sequence) -> None:
        """Append ``events`` (``Event`` protos) in one framed write."""
        self._file.write(frame_records([e.SerializeToString() for e in events]))

    def summaries(self, summaries: Sequence[tuple], wall_time: float | None = None) -> None:
        """Append ``(Summary, step)`` pairs, each as an event (``step=None``: no step, as TensorBoard's
        ``add_summary`` without one), stamped ``wall_time`` (default: now)."""
        now = time.time() if wall_time is None else wall_time
        self.write([self._event(summary=s, wall_time=now) if step is None else
                    self._event(summary=s, wall_time=now, step=int(step)) for s, step in summaries])

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


def text_summary(tag: str, text: str):
    """A TensorBoard text-plugin summary of ``text`` (tag ``<tag>/text_summary``, as ``add_text`` writes it)."""
    from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
    from tensorboard.compat.proto.tensor_pb2 import TensorProto
    from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto
    from tensorboard.plugins.text.plugin_data_pb2 import TextPluginData

    meta = SummaryMetadata(plugin_data=SummaryMetadata.PluginData(
        plugin_name="text", content=TextPluginData(version=0).SerializeToString()))
    tensor = TensorProto(dtype="DT_STRING", string_val=[text.encode("utf_8")],
                         tensor_shape=TensorShapeProto(dim=[TensorShapeProto.Dim(size=1)]))
    return Summary(value=[Summary.Value(tag=tag + "/text_summary", metadata=meta, tensor=tensor)])


def hparams_summaries(hparams: Mapping[str, float | int | str | bool], metrics: Sequence[str]) -> list:
    """The hparams plugin's three summaries (experiment, session start, session end) for ``hparams``
    (numbers, bools as numbers, strings) and the metric tags ``metrics``, as ``add_hparams`` writes them."""
    from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
    from tensorboard.plugins.hparams.api_pb2 import DataType, Experiment, HParamInfo, MetricInfo, MetricName, Status
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData, SessionEndInfo, SessionStartInfo

    start, infos = SessionStartInfo(), []
    for k, v in hparams.items():
        if v is None:
            continue
        if isinstance(v, (int, float)):  # bools too, as add_hparams does
            start.hparams[k].number_value = v
            kind = "DATA_TYPE_FLOAT64"
        elif isinstance(v, str):
            start.hparams[k].string_value = v
            kind = "DATA_TYPE_STRING"
        else:
            raise ValueError(f"hparams[{k!r}]: expected a number, bool or string, got {type(v).__name__}")
        infos.append(HParamInfo(name=k, type=DataType.Value(kind)))
    experiment = Experiment(hparam_infos=infos, metric_infos=[MetricInfo(name=MetricName(tag=m)) for m in metrics])

    def summary(tag: str, **content):
        data = HParamsPluginData(version=0, **content).SerializeToString()
        meta = SummaryMetadata(plugin_data=SummaryMetadata.PluginData(plugin_name="hparams", content=data))
        return Summary(value=[Summary.Value(tag=tag, metadata=meta)])

    return [summary("_hparams_/experiment", experiment=experiment),
            summary("_hparams_/session_start_info", session_start_info=start),
            summary("_hparams_/session_end_info", session_end_info=SessionEndInfo(status=Status.Value("STATUS_SUCCESS")))]


class TensorBoardLog:
    """Means over runs as scalars, the chosen tasks as a histogram, figures and the config.

    ``purge_step``: on resume, the first step this process writes; TensorBoard then ignores what
    earlier processes wrote from that step on.
    """

    default_bins = _default_bins()

    def __init__(self, log_dir: str, *, purge_step: int | None = None) -> None:
        self.log_dir = log_dir
        self.events = EventFile(log_dir, purge_step=purge_step)

    def write_block(self, columns: Sequence[str], steps: np.ndarray, tasks: np.ndarray, values: np.ndarray) -> None:
        """Log a block of rows: ``steps (n,)``, ``tasks (n, R)``, ``values (n, R, C)`` (NaN: not logged).

        One event per step carries all of its scalars (the same values ``add_scalar`` would write,
        one event each): the per-call overhead of the writer was as large as the teaching step.
        """
        from tensorboard.compat.proto.summary_pb2 import Summary

        present = ~np.isnan(values).all(axis=1)  # (n, C): a column this step did not have is not logged
        means, maxes = values.mean(axis=1), values.max(axis=1)  # (n, C)
        tags = [f"metrics/{k}" for k in columns]
        extra = [(j, f"teacher/{k}_max") for j, k in enumerate(columns) if k in ("delta", "beta")]
        later = steps > 0
        histograms = iter(task_histograms(tasks[later], self.default_bins))
        picked = iter(_most_picked(tasks[later]).tolist())
        summaries = []
        for i, step in enumerate(steps.tolist()):
            vals = [Summary.Value(tag=tag, simple_value=float(m)) for tag, m, ok in zip(tags, means[i], present[i]) if ok]
            vals += [Summary.Value(tag=tag, simple_value=float(maxes[i, j])) for j, tag in extra if present[i, j]]
            if step > 0:
                vals.append(Summary.Value(tag="curriculum/task", histo=next(histograms)))
                vals.append(Summary.Value(tag="curriculum/most_picked_task", simple_value=float(next(picked))))
            summaries.append((Summary(value=vals), step))
        self.events.summaries(summaries)

    def add_config(self, text: str, hparams: Mapping[str, float | int | str | bool], final: Mapping[str, float]) -> None:
        """The config as text (step 0), the hparams plugin's session with the ``final`` metrics as
        scalars ``hparam/<name>`` (no step), in this run's directory."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        metrics = {f"hparam/{k}": float(v) for k, v in final.items()}
        self.events.summaries([(text_summary("config", "```\n" + text + "\n```"), 0)])
        self.events.summaries([(s, None) for s in hparams_summaries(dict(hparams), list(metrics))] +
                              [(Summary(value=[Summary.Value(tag=k, simple_value=v)]), None) for k, v in metrics.items()])

    def add_png(self, tag: str, png: bytes, width: int, height: int, step: int) -> None:
        """Log an already encoded PNG (the bytes of the figure file: no second render or encoding)."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        image = Summary.Image(height=height, width=width, colorspace=4, encoded_image_string=png)
        self.events.summaries([(Summary(value=[Summary.Value(tag=tag, image=image)]), step)])

    def flush(self) -> None:
        self.events.flush()

    def close(self) -> None:
        self.events.close()


_CRC_POLY = 0x82F63B78  # CRC-32C (Castagnoli), reflected
_CRC: dict[str, np.ndarray] = {}


def _apply_shift(S: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The register(s) ``v`` (uint32) after the zero bytes whose map ``S (4, 256)`` tabulates:
    the map is linear over GF(2), so it is the XOR of its values on ``v``'s four bytes."""
    return S[0][v & 0xFF] ^ S[1][(v >> 8) & 0xFF] ^ S[2][(v >> 16) & 0xFF] ^ S[3][v >> 24]


def _crc_tables(length: int) -> tuple[np.ndarray, np.ndarray]:
    """``P (L, 256)``: the CRC register's contribution of byte ``b`` followed by ``k`` bytes
    (``P[k, b]``), and ``Z (L + 1,)``: that of the initial register after ``n`` bytes, for
    ``L >= length``. The register update ``c -> T[(c ^ b) & 255] ^ (c >> 8)`` is linear over
    GF(2), so a message's CRC is the XOR of its bytes' contributions. Built by doubling: with
    ``S_m`` the map of ``m`` zero bytes, rows ``m .. 2m`` are ``S_m`` of rows ``0 .. m`` and
    ``S_2m = S_m . S_m`` (the maps are kept too: :func:`_crc_long` chains blocks with one)."""
    have = _CRC.get("P")
    if have is not None and len(have) >= length:
        return have, _CRC["Z"]
    L = 1 << max(10, int(length - 1).bit_length())
    t = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        t = np.where(t & 1, (t >> 1) ^ np.uint32(_CRC_POLY), t >> 1).astype(np.uint32)
    basis = (np.arange(256, dtype=np.uint32)[None, :] << (8 * np.arange(4, dtype=np.uint32))[:, None]).astype(np.uint32)
    S = t[basis & 0xFF] ^ (basis >> 8)  # one zero byte
    P = np.empty((L, 256), dtype=np.uint32)
    Z = np.empty(2 * L, dtype=np.uint32)
    P[0], Z[0] = t, 0xFFFFFFFF
    shifts, m = {}, 1
    while m < 2 * L:
        if m < L:
            P[m: 2 * m] = _apply_shift(S, P[:m])
        Z[m: 2 * m] = _apply_shift(S, Z[:m])
        shifts[m] = S
        S = _apply_shift(S, S)
        m *= 2
    _CRC["P"], _CRC["Z"], _CRC["S"] = P, Z[: L + 1], shifts
    return P, _CRC["Z"]


#: Messages longer than this (a figure's PNG, the config) are cut into blocks of this many bytes, each block's
#: contribution found as above and the blocks chained (:func:`_crc_long`): the tables stay small.
_CRC_BLOCK = 1024


def _crc_long(message: bytes) -> int:
    """CRC-32C (unmasked) of a long message: each block's contribution in one pass, then chained,
    ``acc -> shift(acc) ^ X_j``, starting from the initial register's contribution after the first block."""
    B, n = _CRC_BLOCK, len(message)
    m = -(-n // B)
    first = n - (m - 1) * B  # the first block takes the remainder
    P, Z = _crc_tables(B)
    pos = np.arange(n)
    block_end = np.where(pos < first, first, first + ((pos - first) // B + 1) * B)
    starts = np.concatenate([[0], first + B * np.arange(m - 1)]).astype(np.int64)
    X = np.bitwise_xor.reduceat(P[block_end - 1 - pos, np.frombuffer(message, dtype=np.uint8)], starts).tolist()
    S = _CRC["S"][B].tolist()  # the map of B zero bytes
    acc = int(Z[first]) ^ X[0]
    for x in X[1:]:
        acc = S[0][acc & 255] ^ S[1][acc >> 8 & 255] ^ S[2][acc >> 16 & 255] ^ S[3][acc >> 24] ^ x
    return acc ^ 0xFFFFFFFF


def masked_crc32c_many(chunks: Sequence[bytes]) -> np.ndarray:
    """TensorFlow's masked CRC-32C of every chunk (``(n,)`` uint32), as
    ``tensorboard.compat.tensorflow_stub.pywrap_tensorflow.masked_crc32c`` computes it one by one."""
    n = np.array([len(c) for c in chunks], dtype=np.int64)
    crc = np.zeros(len(n), dtype=np.uint32)  # an empty chunk's CRC is 0
    short = np.flatnonzero((n > 0) & (n <= _CRC_BLOCK))
    if short.size:
        lengths = n[short]
        P, Z = _crc_tables(int(lengths.max()))
        data = np.frombuffer(b"".join(chunks[i] for i in short.tolist()), dtype=np.uint8)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        ends = np.repeat(starts + lengths, lengths)  # each byte's message end
        from_end = ends - 1 - np.arange(len(data))  # bytes after it in its message
        crc[short] = np.bitwise_xor.reduceat(P[from_end, data], starts) ^ Z[lengths] ^ np.uint32(0xFFFFFFFF)
    for i in np.flatnonzero(n > _CRC_BLOCK).tolist():
        crc[i] = _crc_long(chunks[i])
    return (((crc >> 15) | (crc << 17)) + np.uint32(0xA282EAD8)).astype(np.uint32)


def frame_records(records: Sequence[bytes]) -> bytes:
    """The TFRecord bytes of ``records``: per record its length (uint64), the length's masked
    CRC-32C, the data and the data's masked CRC-32C (little-endian), as TensorBoard writes them."""
    heads = [struct.pack("<Q", len(r)) for r in records]
    crcs = masked_crc32c_many([*heads, *records]).tolist()
    m = len(records)
    return b"".join(h + struct.pack("<I", crcs[i]) + r + struct.pack("<I", crcs[m + i])
                    for i, (h, r) in enumerate(zip(heads, records)))


def _most_picked(tasks: np.ndarray) -> np.ndarray:
    """``(n,)``: each row's most frequent task, the smallest on ties (negative tasks count as 0)."""
    t = np.clip(tasks, 0, None)
    if t.size == 0:
        return np.zeros(len(t), dtype=np.int64)
    counts = np.zeros((len(t), int(t.max()) + 1), dtype=np.int64)
    np.add.at(counts, (np.arange(len(t))[:, None], t), 1)
    return counts.argmax(axis=1)


def task_histograms(tasks: np.ndarray, bins: Sequence[float]) -> list:
    """One TensorBoard ``HistogramProto`` per row of ``tasks (n, R)``, with the ``bins`` edges.

    The same protos as ``torch.utils.tensorboard.summary.histogram`` builds row by row (its
    ``np.histogram`` over ~1500 edges was most of a block's logging time), from one bin search
    for the whole block: per row, the buckets from the one before the first filled bin to the last
    filled bin, each with its right edge.
    """
    from tensorboard.compat.proto.summary_pb2 import HistogramProto

    if tasks.size == 0:
        return []
    edges = np.asarray(bins, dtype=np.float64)
    values = tasks.astype(np.float64)
    if values.min() < edges[0] or values.max() > edges[-1]:  # not the car world's case
        from torch.utils.tensorboard.summary import make_histogram

        return [make_histogram(v, bins) for v in values]
    # np.histogram's bins are [e_i, e_{i+1}), the last one closed on the right.
    index = np.minimum(np.searchsorted(edges, values, side="right") - 1, len(edges) - 2)  # (n, R)
    lo, hi = index.min(axis=1), index.max(axis=1)
    sums, squares = values.sum(axis=1), np.einsum("ij,ij->i", values, values)
    mins, maxs = values.min(axis=1), values.max(axis=1)
    limits: dict[tuple[int, int], list[float]] = {}  # right edges: bucket a-1's is e_a, ..., bucket b's is e_{b+1}
    out = []
    for i, (a, b) in enumerate(zip(lo.tolist(), hi.tolist())):
        if (a, b) not in limits:
            limits[a, b] = edges[a: b + 2].tolist()
        counts = np.bincount(index[i] - (a - 1), minlength=b - a + 2)  # the empty bucket left of the first, a .. b
        out.append(HistogramProto(min=mins[i], max=maxs[i], num=values.shape[1], sum=sums[i], sum_squares=squares[i],
                                  bucket_limit=limits[a, b], bucket=counts.tolist()))
    return out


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
