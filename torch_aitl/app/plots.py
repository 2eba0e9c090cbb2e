"""Figures of the paper: convergence (Fig. 2 a-c) and curriculum (Fig. 3), from metrics tables.

Inputs are ``{label: {column: (T + 1, R) array}}`` as returned by
:func:`torch_aitl.app.records.read_metrics` (or built from a :class:`~torch_aitl.experiment.History`).
Figures are drawn on matplotlib's Agg canvas through its object API (no pyplot, so no GUI
backend and no global figure registry); this module imports only numpy and matplotlib.
"""

from __future__ import annotations

import io
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.font_manager import FontProperties
from matplotlib.mathtext import MathTextParser
from matplotlib.ticker import NullLocator

__all__ = ["convergence_figure", "curriculum_figure", "png_bytes", "render", "draw", "warm_up"]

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


def convergence_figure(tables: Mapping[str, Table], *, mu_tasks: Sequence[int] = (4, 7),
                       features: Sequence[str] = ("grass", "HOV")) -> Figure:
    """Fig. 2: (a) ``||lambda_t - lambda*||``, (b) ``mu`` distance on the probe tasks, (c) on probe features.

    Mean and standard error over runs, one colour per teacher (label).
    """
    # A fixed layout (no tight or constrained layout): each of those costs extra draw passes.
    fig = _figure(figsize=(15, 4))
    axes = fig.subplots(1, 3, gridspec_kw=dict(left=0.055, right=0.99, bottom=0.13, top=0.92, wspace=0.18))
    for ax, title in zip(axes, (r"(a) $\|\lambda_t - \lambda^*\|_2$", r"(b) $\|\mu^{\pi_t,s} - \mu^{\pi^*,s}\|_2$ per task",
                                r"(c) $|\mu^{\pi_t,s}_f - \mu^{\pi^*,s}_f|$ per feature")):
        _title(ax, title)
        ax.set_xlabel("t (demonstrations)")
    for ax in axes:
        ax.set_yscale("log")
        # No minor ticks: a log axis makes ~40 of them per panel, and creating tick artists was
        # most of this figure's drawing time; the decade ticks and the grid carry the reading.
        ax.yaxis.set_minor_locator(NullLocator())
        ax.grid(alpha=0.3)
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
    return fig


def curriculum_figure(task_tables: Mapping[str, np.ndarray], num_tasks: int = 8) -> Figure:
    """Fig. 3: for each setting, the share of runs that picked each task at each step (a heatmap).

    Args:
        task_tables: ``{label: (T + 1, R) tasks}`` (row 0, the initial row with -1, is skipped).
    """
    n = len(task_tables)
    shares = []
    for tasks in task_tables.values():
        tasks = np.asarray(tasks)[1:].astype(int)
        shares.append(np.stack([(tasks == k).mean(1) for k in range(num_tasks)]))  # (K, T)
    width = 4.5 * n + 1
    fig = _figure(figsize=(width, 3.6))
    # Placed by hand (see convergence_figure); the colour bar takes its room from the heatmaps.
    axes = list(fig.subplots(1, n, squeeze=False, gridspec_kw=dict(left=0.75 / width, right=1 - 0.5 / width,
                                                                  bottom=0.14, top=0.91, wspace=0.3))[0])
    for ax, label, share in zip(axes, task_tables, shares):
        im = ax.imshow(share, aspect="auto", origin="lower", cmap="Blues", vmin=0, vmax=1,
                       extent=(0.5, share.shape[1] + 0.5, -0.5, num_tasks - 0.5), interpolation="nearest")
        ticks = range(0, num_tasks, max(1, num_tasks // 16))  # at most ~16 labels (Taxi has 300 tasks)
        _title(ax, label)
        ax.set(xlabel="t (demonstrations)", ylabel="task picked", yticks=ticks, yticklabels=[f"T{k}" for k in ticks])
    fig.colorbar(im, ax=axes, label="share of runs", fraction=0.04 if n > 1 else 0.06, pad=0.02)
    return fig


def _title(ax, text: str) -> None:
    # y=1.0 is where matplotlib's automatic placement puts it (nothing is drawn above these axes;
    # the PNG is byte-identical), without the layout pass over every tick label that placement
    # makes (0.05 s of the convergence figure).
    ax.set_title(text, y=1.0)


def _figure(figsize: tuple[float, float]) -> Figure:
    """A figure on its own Agg canvas."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig: Figure, *, dpi: int = 110) -> tuple[bytes, tuple[int, int]]:
    """Render ``fig`` once and encode it as PNG: ``(png, (width, height))`` in pixels."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    height, width = np.asarray(fig.canvas.buffer_rgba()).shape[:2]  # the canvas savefig just drew
    return buf.getvalue(), (width, height)


def warm_up() -> None:
    """Load what the first figure would otherwise load as it draws: the default font and
    matplotlib's mathtext grammar, built on the first formula laid out (0.2 s here; each
    formula after it takes milliseconds). Every figure has formulas: titles and log-axis labels."""
    MathTextParser("agg").parse(r"$\mathdefault{10^{-2}}$", 110, FontProperties())


def render(request: Mapping[str, Any]) -> tuple[bytes, np.ndarray]:
    """Draw one figure of a request: its PNG and its ``(height, width, 4)`` uint8 RGBA pixels.

    ``request["kind"]``: ``"convergence"`` (keys ``tables``, ``mu_tasks``, ``features``) or
    ``"curriculum"`` (keys ``task_tables``, ``num_tasks``); ``dpi`` optional.
    """
    if request["kind"] == "convergence":
        fig = convergence_figure(request["tables"], mu_tasks=request["mu_tasks"], features=request["features"])
    elif request["kind"] == "curriculum":
        fig = curriculum_figure(request["task_tables"], num_tasks=request["num_tasks"])
    else:
        raise ValueError(f"figure kind: expected 'convergence' or 'curriculum', got {request['kind']!r}")
    png, _ = png_bytes(fig, dpi=int(request.get("dpi", 110)))
    return png, np.asarray(fig.canvas.buffer_rgba())  # the canvas savefig just drew


def draw(request: Mapping[str, Any]) -> tuple[int, int]:
    """Draw one figure of a request (:func:`render`) and write its PNG to ``request["path"]``;
    returns ``(width, height)``."""
    png, pixels = render(request)
    with open(request["path"], "wb") as f:
        f.write(png)
    return pixels.shape[1], pixels.shape[0]
