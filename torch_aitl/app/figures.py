"""A run's figures, drawn while the run teaches where the platform allows it.

:class:`FigureDrawer` starts worker processes (``concurrent.futures.ProcessPoolExecutor``) when
a run that draws figures begins (two for a sweep's, where there are two cores). On Linux a worker is forked: it starts with the run's imports
and imports matplotlib (:mod:`torch_aitl.app.plots`) on the other core while the run sets up and
teaches, instead of after it; :meth:`FigureDrawer.submit` hands it a finished run's figures, which
it draws (PNG files and TensorBoard images) while the run writes its last checkpoint. Elsewhere,
or if the worker cannot start or dies, the figures are drawn in the run's own process; the files
are the same either way.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Mapping, Sequence

__all__ = ["FigureDrawer"]


def _start_worker() -> None:
    # A Ctrl-C (or a SIGTERM) meant for the run reaches the whole process group: the run handles
    # it (it stops after a checkpoint); the worker lets it pass and ends when the run shuts the pool down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _warm_up() -> None:
    importlib.import_module("torch_aitl.app.plots").warm_up()
    importlib.import_module("torch.utils.tensorboard")


def _draw(request: Mapping[str, Any]) -> tuple[int, int]:
    """Write the request's PNG and, with ``request["tensorboard"] = {"log_dir", "tag", "step"}``,
    the same pixels as a TensorBoard image (an event file of its own in ``log_dir``)."""
    from .plots import render

    png, pixels = render(request)
    with open(request["path"], "wb") as f:
        f.write(png)
    tb = request.get("tensorboard")
    if tb is not None:
        from .records import TensorBoardLog

        log = TensorBoardLog(tb["log_dir"])
        log.add_image(tb["tag"], pixels, tb["step"])
        log.close()
    return pixels.shape[1], pixels.shape[0]


class FigureDrawer:
    """Draws :func:`torch_aitl.app.plots.render` requests to their PNG files (and TensorBoard), in a
    worker process where one can be forked."""

    def __init__(self, figures: int = 2, *, worker: bool = True) -> None:
        """``figures``: how many the run will draw (two workers draw four or more, one fewer);
        ``worker=False`` draws them in this process."""
        self._pool: ProcessPoolExecutor | None = None
        if not worker or sys.platform != "linux":  # fork is the start method that brings the run's imports along
            return
        try:
            workers = max(1, min(2, os.cpu_count() or 1, figures // 2))  # a sweep's on two cores: the run only waits
            self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                             initializer=_start_worker)
            for _ in range(workers):
                self._pool.submit(_warm_up)
        except (OSError, RuntimeError):  # no process to be had: draw here
            self.close()

    def submit(self, requests: Sequence[Mapping[str, Any]]) -> Callable[[], list[tuple[int, int]]]:
        """Start drawing every request's PNG (in the worker: the caller goes on meanwhile); the
        function returned waits for them and returns each one's ``(width, height)`` in request order."""
        futures = None
        if self._pool is not None:
            try:
                futures = [self._pool.submit(_draw, r) for r in requests]
            except (BrokenProcessPool, RuntimeError, OSError):  # no worker any more: draw here
                self.close()

        def result() -> list[tuple[int, int]]:
            if futures is not None:
                try:
                    return [f.result() for f in futures]
                except (BrokenProcessPool, OSError):  # the worker died (not an error of a figure): draw here
                    self.close()
            return [_draw(r) for r in requests]

        return result

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
