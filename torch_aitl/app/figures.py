"""A run's figures, drawn while the run teaches where the platform allows it.

:class:`FigureDrawer` starts worker processes (``concurrent.futures.ProcessPoolExecutor``) when
a run that draws figures begins (two for a sweep's, where there are two cores). On Linux a worker is forked: it starts with the run's imports
and imports matplotlib (:mod:`torch_aitl.app.plots`) on the other core while the run sets up and
teaches, instead of after it. Elsewhere, or if the worker cannot start or dies, the figures are
drawn in the run's own process; the PNG files are the same either way.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Mapping, Sequence

__all__ = ["FigureDrawer"]


def _start_worker() -> None:
    # A Ctrl-C (or a SIGTERM) meant for the run reaches the whole process group: the run handles
    # it (it stops after a checkpoint); the worker lets it pass and ends when the run shuts the pool down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _warm_up() -> None:
    importlib.import_module("torch_aitl.app.plots")


def _draw(request: Mapping[str, Any]) -> tuple[int, int]:
    from .plots import draw

    return draw(request)


class FigureDrawer:
    """Draws :func:`torch_aitl.app.plots.draw` requests, in a worker process where one can be forked."""

    def __init__(self, figures: int = 2) -> None:
        """``figures``: how many the run will draw (two workers draw four or more, one fewer)."""
        self._pool: ProcessPoolExecutor | None = None
        if sys.platform != "linux":  # fork is the start method that brings the run's imports along
            return
        try:
            workers = max(1, min(2, os.cpu_count() or 1, figures // 2))  # a sweep's on two cores: the run only waits
            self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                             initializer=_start_worker)
            for _ in range(workers):
                self._pool.submit(_warm_up)
        except (OSError, RuntimeError):  # no process to be had: draw here
            self.close()

    def draw(self, requests: Sequence[Mapping[str, Any]]) -> list[tuple[int, int]]:
        """Write every request's PNG; returns each one's ``(width, height)`` in request order."""
        if self._pool is not None:
            try:
                return list(self._pool.map(_draw, requests))
            except (BrokenProcessPool, OSError):  # the worker died (not an error of a figure): draw here
                self.close()
        return [_draw(r) for r in requests]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
