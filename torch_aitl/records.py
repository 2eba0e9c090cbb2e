"""Where results go: a long-format ``metrics.csv`` (one row per run and step) and TensorBoard.

Both are streamed and flushed as the experiment runs, so an interrupted run leaves usable logs.
"""

from __future__ import annotations

import csv
import os
from typing import Mapping

import numpy as np
import torch

Tensor = torch.Tensor
ID_COLUMNS = ("teacher", "run", "step", "task")


class MetricsCSV:
    """Append rows ``teacher, run, step, task, <metrics...>`` to ``path``; columns fixed by the first row.

    With ``resume=True`` an existing file is truncated to the steps ``< resume_from`` and appended to.
    """

    def __init__(self, path: str, teacher: str, run_ids: list[int], columns: list[str], *,
                 resume_from: int | None = None) -> None:
        self.path, self.teacher, self.run_ids = path, teacher, list(run_ids)
        self.columns = list(ID_COLUMNS) + list(columns)
        mode = "w"
        if resume_from is not None and os.path.exists(path):
            with open(path, newline="") as f:
                rows = list(csv.reader(f))
            if rows:
                if rows[0] != self.columns:
                    raise ValueError(f"resume: {path} has columns {rows[0]}, expected {self.columns}")
                step_col = self.columns.index("step")
                keep = [r for r in rows[1:] if int(r[step_col]) < resume_from]
                with open(path + ".tmp", "w", newline="") as f:
                    w = csv.writer(f)
                    w.writerow(self.columns)
                    w.writerows(keep)
                os.replace(path + ".tmp", path)
                mode = "a"
        self._file = open(path, mode, newline="")
        self._writer = csv.writer(self._file)
        if mode == "w":
            self._writer.writerow(self.columns)

    def write(self, step: int, row: Mapping[str, Tensor]) -> None:
        """Write one row per run. ``row[name]`` is ``(R,)``; a column missing from ``row`` is written as NaN."""
        cols = self.columns[len(ID_COLUMNS):]
        values = np.stack([row[c].detach().cpu().double().numpy() if c in row else np.full(len(self.run_ids), np.nan) for c in cols], 1)
        tasks = row["task"].cpu().numpy()
        for i, r in enumerate(self.run_ids):
            self._writer.writerow([self.teacher, r, step, int(tasks[i])] + [f"{v:.10g}" for v in values[i]])

    def flush(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()


def read_metrics(path: str) -> dict[str, dict[str, np.ndarray]]:
    """Read a ``metrics.csv`` back: ``{teacher: {column: (T + 1, R) array}}`` (rows ordered by step, run)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        columns = reader.fieldnames or []
    out: dict[str, dict[str, np.ndarray]] = {}
    for teacher in sorted({r["teacher"] for r in rows}):
        sub = [r for r in rows if r["teacher"] == teacher]
        steps = sorted({int(r["step"]) for r in sub})
        runs = sorted({int(r["run"]) for r in sub})
        si, ri = {s: i for i, s in enumerate(steps)}, {r: i for i, r in enumerate(runs)}
        table = {}
        for c in columns:
            if c == "teacher":
                continue
            arr = np.full((len(steps), len(runs)), np.nan)
            for r in sub:
                arr[si[int(r["step"])], ri[int(r["run"])]] = float(r[c])
            table[c] = arr
        out[teacher] = table
    return out


class TensorBoardLog:
    """Means over runs as scalars, the chosen tasks as a histogram, figures and the config."""

    def __init__(self, log_dir: str, *, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=log_dir, purge_step=purge_step)

    def write(self, step: int, row: Mapping[str, Tensor]) -> None:
        for k, v in row.items():
            if k == "task":
                if step > 0:
                    self.writer.add_histogram("curriculum/task", v.cpu(), step)
                    counts = torch.bincount(v.clamp_min(0).cpu(), minlength=int(v.max()) + 1)
                    self.writer.add_scalar("curriculum/most_picked_task", int(counts.argmax()), step)
                continue
            v = v.detach().double()
            self.writer.add_scalar(f"metrics/{k}", float(v.mean()), step)
            if k in ("delta", "beta"):
                self.writer.add_scalar(f"teacher/{k}_max", float(v.max()), step)

    def add_config(self, text: str, hparams: Mapping[str, float | int | str | bool], final: Mapping[str, float]) -> None:
        self.writer.add_text("config", "```\n" + text + "\n```", 0)
        self.writer.add_hparams(dict(hparams), {f"hparam/{k}": float(v) for k, v in final.items()}, run_name=".")

    def add_figure(self, tag: str, fig, step: int) -> None:
        self.writer.add_figure(tag, fig, step, close=False)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
