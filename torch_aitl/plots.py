"""Figures of the paper: convergence (Fig. 2 a-c) and curriculum (Fig. 3), from metrics tables.

Inputs are ``{label: {column: (T + 1, R) array}}`` as returned by
:func:`torch_aitl.records.read_metrics` (or built from a :class:`~torch_aitl.experiment.History`).

This module imports only numpy and matplotlib, so that :func:`serve` can run it by path in a
separate process (``torch_aitl.runner`` starts one when a run begins: matplotlib's import,
half a second or more, then overlaps the teaching loop instead of following it).
"""

from __future__ import annotations

import io
import os
import pickle
import select
import sys
import traceback
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg, RendererAgg
from matplotlib.figure import Figure
from matplotlib.ticker import NullLocator
from matplotlib.transforms import Bbox

__all__ = ["convergence_figure", "curriculum_figure", "png_bytes", "close", "draw", "draw_all", "warm_up", "frame", "serve"]

Table = Mapping[str, np.ndarray]


def _mean_se(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = np.nanmean(a, axis=1)
    n = np.sum(~np.isnan(a), axis=1).clip(min=1)
    se = np.nanstd(a, axis=1, ddof=1 if a.shape[1] > 1 else 0) / np.sqrt(n)
    return mean, se


def _band(ax, a: np.ndarray, label: str, **kw) -> None:
    mean, se = _mean_se(a)
    t = np.arange(len(mean))
    (line,) = ax.plot(t, mean, label=label, **kw)
    ax.fill_between(t, mean - se, mean + se, color=line.get_color(), alpha=0.2, linewidth=0)


#: Figures kept for the next one of the same kind and layout (:func:`convergence_figure`,
#: :func:`curriculum_figure` with ``reuse=True``): building the axes, their ticks and titles was
#: about half of a figure's drawing time. Only the data artists change; the pixels are those of a
#: fresh figure (tested).
_KEPT: dict[tuple, Figure] = {}


def _clear_data(ax) -> None:
    """Remove what :func:`convergence_figure` plotted on ``ax``: its lines, bands and legend, the
    data limits (autoscaling starts afresh) and the place in the colour cycle."""
    for artist in [*ax.lines, *ax.collections]:
        artist.remove()
    if ax.legend_ is not None:
        ax.legend_.remove()
    ax.dataLim = Bbox.null()
    ax.ignore_existing_data_limits = True
    ax.set_prop_cycle(None)


def convergence_figure(tables: Mapping[str, Table], *, mu_tasks: Sequence[int] = (4, 7),
                       features: Sequence[str] = ("grass", "HOV"), reuse: bool = False):
    """Fig. 2: (a) ``||lambda_t - lambda*||``, (b) ``mu`` distance on the probe tasks, (c) on probe features.

    Mean and standard error over runs, one colour per teacher (label). ``reuse``: draw into the
    figure the last ``reuse`` call returned (its axes, ticks and titles kept, its data replaced),
    which must be done with by then; the picture is the same.
    """
    # Reused only when every panel gets data (an empty log axis keeps the limits it had).
    reuse = reuse and all(any(c in tab and np.isfinite(tab[c]).any() for tab in tables.values() for c in cols)
                          for cols in (["lambda_dist"], [f"mu_dist_T{k}" for k in mu_tasks], [f"mu_gap_{f}" for f in features]))
    fig = _KEPT.pop(("convergence",), None) if reuse else None
    if fig is None:
        # A fixed layout (no tight or constrained layout): each of those costs extra draw passes.
        fig = _figure(figsize=(15, 4))
        axes = fig.subplots(1, 3, gridspec_kw=dict(left=0.055, right=0.99, bottom=0.13, top=0.92, wspace=0.18))
        axes[0].set(title=r"(a) $\|\lambda_t - \lambda^*\|_2$", xlabel="t (demonstrations)")
        axes[1].set(title=r"(b) $\|\mu^{\pi_t,s} - \mu^{\pi^*,s}\|_2$ per task", xlabel="t (demonstrations)")
        axes[2].set(title=r"(c) $|\mu^{\pi_t,s}_f - \mu^{\pi^*,s}_f|$ per feature", xlabel="t (demonstrations)")
        for ax in axes:
            ax.set_yscale("log")
            # No minor ticks: a log axis makes ~40 of them per panel, and creating tick artists was
            # most of this figure's drawing time; the decade ticks and the grid carry the reading.
            ax.yaxis.set_minor_locator(NullLocator())
            ax.grid(alpha=0.3)
    else:
        axes = fig.axes
        for ax in axes:
            _clear_data(ax)
    styles = ["-", "--", ":", "-."]
    for i, (label, tab) in enumerate(tables.items()):
        _band(axes[0], tab["lambda_dist"], label)
        for j, k in enumerate(mu_tasks):
            if f"mu_dist_T{k}" in tab:
                _band(axes[1], tab[f"mu_dist_T{k}"], f"{label} T{k}", linestyle=styles[j % 4], color=f"C{i}")
        for j, f in enumerate(features):
            if f"mu_gap_{f}" in tab:
                _band(axes[2], tab[f"mu_gap_{f}"], f"{label} {f}", linestyle=styles[j % 4], color=f"C{i}")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:  # panel (c) is empty on worlds without feature probes
            ax.legend(fontsize=8)
    if reuse:
        fig._aitl_kept = ("convergence",)
    return fig


def curriculum_figure(task_tables: Mapping[str, np.ndarray], num_tasks: int = 8, *, reuse: bool = False):
    """Fig. 3: for each setting, the share of runs that picked each task at each step (a heatmap).

    Args:
        task_tables: ``{label: (T + 1, R) tasks}`` (row 0, the initial row with -1, is skipped).
        reuse: as for :func:`convergence_figure` (for the same number of settings, tasks and steps).
    """
    n = len(task_tables)
    shares = []
    for tasks in task_tables.values():
        tasks = np.asarray(tasks)[1:].astype(int)
        shares.append(np.stack([(tasks == k).mean(1) for k in range(num_tasks)]))  # (K, T)
    key = ("curriculum", n, num_tasks, tuple(s.shape[1] for s in shares))
    fig = _KEPT.pop(key, None) if reuse else None
    if fig is not None:
        for ax, label, share in zip(fig.axes, task_tables, shares):
            ax.images[0].set_data(share)
            ax.set_title(label)
    else:
        width = 4.5 * n + 1
        fig = _figure(figsize=(width, 3.6))
        # Placed by hand (see convergence_figure); the colour bar takes its room from the heatmaps.
        axes = list(fig.subplots(1, n, squeeze=False, gridspec_kw=dict(left=0.75 / width, right=1 - 0.5 / width,
                                                                      bottom=0.14, top=0.91, wspace=0.3))[0])
        for ax, label, share in zip(axes, task_tables, shares):
            im = ax.imshow(share, aspect="auto", origin="lower", cmap="Blues", vmin=0, vmax=1,
                           extent=(0.5, share.shape[1] + 0.5, -0.5, num_tasks - 0.5), interpolation="nearest")
            ticks = range(0, num_tasks, max(1, num_tasks // 16))  # at most ~16 labels (Taxi has 300 tasks)
            ax.set(title=label, xlabel="t (demonstrations)", ylabel="task picked", yticks=ticks,
                   yticklabels=[f"T{k}" for k in ticks])
        fig.colorbar(im, ax=axes, label="share of runs", fraction=0.04 if n > 1 else 0.06, pad=0.02)
    if reuse:
        fig._aitl_kept = key
    return fig


_RENDERERS: dict[tuple[int, int, float], RendererAgg] = {}


class _Canvas(FigureCanvasAgg):
    """An Agg canvas whose renderer is shared by every figure of the same pixel size drawn here.

    matplotlib caches text metrics and parsed mathtext (titles, the log axes' ``10^k`` tick
    labels) per renderer, and a new canvas makes a new renderer: shared, the second figure of a
    size finds those caches filled (the figure process fills them before the data arrives,
    :func:`warm_up`). The renderer clears its buffer before each draw, so the pixels are those
    of a fresh one.
    """

    def get_renderer(self):
        w, h = self.get_width_height(physical=True)
        key = w, h, self.figure.dpi
        if self._lastKey != key:
            renderer = _RENDERERS.get(key)
            if renderer is None:
                renderer = RendererAgg(w, h, self.figure.dpi)
                if _RENDERERS:  # one mathtext parser (and its cache of parsed strings) for all sizes
                    renderer.mathtext_parser = next(iter(_RENDERERS.values())).mathtext_parser
                _RENDERERS[key] = renderer
            self.renderer, self._lastKey = renderer, key
        return self.renderer


def _figure(figsize: tuple[float, float]) -> Figure:
    """A figure on its own Agg canvas: no pyplot, so no GUI backend and no global figure registry."""
    fig = Figure(figsize=figsize)
    _Canvas(fig)
    return fig


def png_bytes(fig: Figure, *, dpi: int = 110) -> tuple[bytes, tuple[int, int]]:
    """Render ``fig`` once and encode it as PNG: ``(png, (width, height))`` in pixels."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    height, width = np.asarray(fig.canvas.buffer_rgba()).shape[:2]  # the canvas savefig just drew
    return buf.getvalue(), (width, height)


def close(fig: Figure) -> None:
    """Release ``fig`` (figures made here are not in pyplot's registry: nothing else holds them);
    one drawn with ``reuse=True`` is kept for the next of its layout."""
    key = getattr(fig, "_aitl_kept", None)
    if key is not None:
        _KEPT[key] = fig


def draw(request: Mapping[str, Any]) -> tuple[int, int]:
    """Draw one figure of a request and write its PNG to ``request["path"]``; returns ``(width, height)``.

    ``request["kind"]``: ``"convergence"`` (keys ``tables``, ``mu_tasks``, ``features``) or
    ``"curriculum"`` (keys ``task_tables``, ``num_tasks``); ``dpi`` optional.
    """
    if request["kind"] == "convergence":
        fig = convergence_figure(request["tables"], mu_tasks=request["mu_tasks"], features=request["features"],
                                 reuse=True)
    elif request["kind"] == "curriculum":
        fig = curriculum_figure(request["task_tables"], num_tasks=request["num_tasks"], reuse=True)
    else:
        raise ValueError(f"figure kind: expected 'convergence' or 'curriculum', got {request['kind']!r}")
    png, size = png_bytes(fig, dpi=int(request.get("dpi", 110)))
    close(fig)
    with open(request["path"], "wb") as f:
        f.write(png)
    return size


def warm_up(dpi: int = 110) -> None:
    """Draw a convergence figure of made-up data, to nowhere, so that the real one finds
    matplotlib's fonts loaded, its mathtext parser built and its caches of text metrics and parsed
    titles and tick labels filled (:class:`_Canvas`): about a third of a first convergence
    figure's drawing time, and both figures' axes, which the real ones reuse (``reuse=True``).
    The figure process does this while the run teaches."""
    t = np.arange(301.0)[:, None]
    fall = np.exp(-t / np.array([[20.0, 40.0, 80.0]])) + 1e-3  # (T + 1, 3): 1 .. 1e-3
    tables = {"warm-up": {"lambda_dist": 10 * fall, "mu_dist_T0": fall, "mu_dist_T1": 1e-3 * fall,
                          "mu_gap_a": 1e-2 * fall, "mu_gap_b": 1e-5 * fall}}
    fig = convergence_figure(tables, mu_tasks=(0, 1), features=("a", "b"), reuse=True)
    # And a one-panel curriculum figure of the default run's size (300 steps, 8 tasks), which the
    # run's own then reuses (its axes, ticks and colour bar built).
    tasks = (np.arange(301)[:, None] + np.arange(3)[None, :]) % 8
    for fig in (fig, curriculum_figure({"warm-up": tasks}, num_tasks=8, reuse=True)):
        dpi0 = fig.dpi
        fig.set_dpi(dpi)  # what png_bytes' savefig sets: the same renderer
        fig.canvas.draw()
        fig.set_dpi(dpi0)  # and, as savefig, restores
        close(fig)


def _cost(request: Mapping[str, Any]) -> int:
    """A request's drawing time, roughly, in units of a one-panel curriculum figure."""
    return 3 if request["kind"] == "convergence" else len(request.get("task_tables", ())) or 1


def _reopen_fonts(check: bool = False) -> bool:
    """In a forked copy: forget every loaded font, so that the copy opens the font files again.

    An open file shares its read offset with the process it was inherited from, and FreeType
    reading glyphs through one offset from two processes at once reads garbage ("too many
    hints"). matplotlib keeps fonts in its font cache and in its cache of parsed mathtext (which
    holds the fonts its glyphs are drawn from): both are emptied. ``check=True`` only says
    whether this matplotlib has those caches (without them nothing is forked).
    """
    from matplotlib import font_manager
    from matplotlib.mathtext import MathTextParser

    caches = [getattr(getattr(font_manager, "_get_font", None), "cache_clear", None),
              getattr(getattr(MathTextParser, "_parse_cached", None), "cache_clear", None)]
    if check or None in caches:
        return None not in caches
    for clear in caches:
        clear()
    return True


def draw_all(requests: Sequence[Mapping[str, Any]], processes: int = 1) -> list[tuple[int, int]]:
    """:func:`draw` every request; with ``processes > 1`` (and ``os.fork``), in that many processes
    at once: this one and forked copies, each with a share of about equal cost. The sizes come
    back in request order; a copy that fails raises ``RuntimeError`` with its traceback."""
    n = len(requests)
    processes = max(1, min(processes, n)) if hasattr(os, "fork") and _reopen_fonts(check=True) else 1
    shares: list[list[int]] = [[] for _ in range(processes)]
    load = [0] * processes
    for i in sorted(range(n), key=lambda i: -_cost(requests[i])):  # longest first, to the least loaded
        j = load.index(min(load))
        shares[j].append(i)
        load[j] += _cost(requests[i])
    children = []
    for share in shares[1:]:
        read_fd, write_fd = os.pipe()
        pid = os.fork()
        if pid == 0:  # the copy: draw its share, send the sizes, and end without any clean-up
            code = 0
            try:
                os.close(read_fd)
                _reopen_fonts()
                try:
                    reply: Any = [draw(requests[i]) for i in share]
                except BaseException:  # noqa: BLE001 - reported to the parent
                    reply = {"error": traceback.format_exc()}
                with os.fdopen(write_fd, "wb") as f:
                    f.write(pickle.dumps(reply))
            except BaseException:  # noqa: BLE001
                code = 1
            os._exit(code)
        os.close(write_fd)
        children.append((pid, read_fd, share))
    sizes: list[Any] = [None] * n
    errors = []
    try:
        for i in shares[0]:
            sizes[i] = draw(requests[i])
    finally:
        for pid, read_fd, share in children:
            with os.fdopen(read_fd, "rb") as f:
                data = f.read()
            os.waitpid(pid, 0)
            reply = pickle.loads(data) if data else {"error": "the drawing process died"}
            if isinstance(reply, dict):
                errors.append(reply["error"])
            else:
                for i, size in zip(share, reply):
                    sizes[i] = size
    if errors:
        raise RuntimeError("a figure failed in a drawing process:\n" + errors[0])
    return sizes


def _read_frame(stream) -> bytes | None:
    """One message of the figure process's pipe: an 8-byte length, then that many bytes (``None``: the end)."""
    head = stream.read(8)
    if len(head) < 8:
        return None
    n = int.from_bytes(head, "little")
    data = stream.read(n)
    return data if len(data) == n else None


def frame(data: bytes) -> bytes:
    """``data`` as one message of the figure process's pipe (:func:`serve`)."""
    return len(data).to_bytes(8, "little") + data


def serve(stdin=None, stdout=None, *, processes: int | None = None) -> None:
    """The figure process: fill matplotlib's caches (:func:`warm_up`) while waiting, then, for each
    message on ``stdin`` (from the process that started this one, nobody else: a pickled list of
    :func:`draw` requests, :func:`frame`d), draw them (:func:`draw_all`, on every core this process
    may use: the run only waits meanwhile) and send back a framed pickle of ``[(width, height)]``
    or ``{"error": traceback}``. A run sends its figures, a sweep's report its own later, in the
    same warm process. The end of ``stdin`` (the run ended, stopped or drew nothing) ends it."""
    stdin = sys.stdin.buffer if stdin is None else stdin
    stdout = sys.stdout.buffer if stdout is None else stdout
    if processes is None:
        processes = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)

    try:
        waiting = bool(select.select([stdin], [], [], 0)[0])  # the requests (or the end) came already
    except (OSError, ValueError, TypeError):  # not a pipe (a test's buffer)
        waiting = False
    if not waiting:
        try:
            warm_up()
        except Exception:  # noqa: BLE001 - only a head start: the real figures report their own errors
            pass
    while True:
        data = _read_frame(stdin)
        if not data:
            return
        try:
            reply: Any = draw_all(pickle.loads(data), processes)
        except Exception:  # noqa: BLE001 - reported to the run, which then draws in its own process
            reply = {"error": traceback.format_exc()}
        stdout.write(frame(pickle.dumps(reply)))
        stdout.flush()
