"""The teachers' comparison: a table and a figure from a sweep of ``train.py`` jobs, SCOT's table beside it.

``python train.py -m experiment=teachers`` runs one job per teacher (agnostic, blackbox,
curriculum, assistive with limited feedback, assistive, synthetic) and, through the Hydra
callback :class:`TeachersReport`, writes ``<sweep dir>/teachers/``: ``table.md``, ``teachers.png``
and ``report.json``. ``python -m torch_aitl.app.comparison <sweep dir> [--no-scot]`` rebuilds it from
any sweep directory.

For every job: the demonstrations needed until the mean over runs of ``||lambda_t - lambda*||``,
and of the value gap ``V*(P0) - V^{pi_t}(P0)``, is at most 50%, 25% and 10% of its value before
any demonstration and stays there (:func:`demonstrations_needed`), and both final means. SCOT
(:func:`torch_aitl.scot.run_config`) runs on the jobs' world with its default settings.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
from hydra.experimental.callback import Callback
from omegaconf import OmegaConf

from .records import read_metrics
from .report import check_sweep_dir, demonstrations_needed, job_status

__all__ = ["FRACTIONS", "collect_jobs", "label", "comparison_table", "comparison_report",
           "TeachersReport", "PAPER_NAMES", "curriculum_paper_report", "CurriculumPaperReport"]

FRACTIONS = (0.5, 0.25, 0.1)
CURVES = (("lambda_dist", "||lambda_t - lambda*||"), ("value_gap", "value gap V*(P0) - V^pi_t(P0)"))


def label(teacher: dict) -> str:
    """A job's row name: the teacher and the options that make it another teacher."""
    name = str(teacher.get("name"))
    if name == "assistive" and teacher.get("feedback", "omniscient") == "rollouts":
        return f"assistive, limited feedback (rollouts={teacher.get('rollouts')})"
    if name == "curriculum":
        variant = {"cur": "CUR", "learner": "Cur-L"}.get(teacher.get("variant", "cur"), teacher.get("variant"))
        return f"curriculum ({variant}{', per demo' if teacher.get('aggregate') == 'demo' else ''})"
    return name


def collect_jobs(sweep_dir: str) -> list[dict[str, Any]]:
    """Every job under ``sweep_dir``, in job order: its label, config and metrics table.

    Refuses a job that did not finish (no ``summary.json``, or fewer steps in ``metrics.csv``
    than configured): a comparison of curves cut at different lengths would mislead.
    """
    jobs, unfinished = [], []
    paths = sorted(Path(sweep_dir).glob("*/.hydra/config.yaml"), key=lambda p: (len(p.parts[-3]), p.parts[-3]))
    for cfg_path in paths:
        job_dir = cfg_path.parent.parent
        cfg = OmegaConf.to_container(OmegaConf.load(cfg_path), resolve=True)
        metrics = job_dir / "metrics.csv"
        status = job_status(job_dir, int(cfg["steps"]))
        if status is not None or not metrics.exists():
            unfinished.append(f"{job_dir} ({status or 'no metrics.csv'})")
            continue
        tables = read_metrics(str(metrics))
        table = tables.get(str(cfg["teacher"]["name"]))
        if table is None or table["lambda_dist"].shape[0] != int(cfg["steps"]) + 1:
            unfinished.append(str(job_dir))
            continue
        jobs.append({"dir": str(job_dir), "label": label(cfg["teacher"]), "config": cfg, "table": table})
    if unfinished:
        raise ValueError(f"comparison: jobs that did not finish: {unfinished}; expected every job of the sweep to "
                         "have run all its steps (rerun them, or resume=<job dir>)")
    if not jobs:
        raise ValueError(f"comparison: no train.py job under {sweep_dir}; expected <job>/.hydra/config.yaml")
    return jobs


def _summary(job: dict) -> dict[str, Any]:
    tab = job["table"]
    T, R = tab["lambda_dist"].shape[0] - 1, tab["lambda_dist"].shape[1]
    out: dict[str, Any] = {"label": job["label"], "dir": job["dir"], "runs": R, "steps": T}
    for key, _ in CURVES:
        curve = tab[key]
        out[key] = {"initial": float(np.nanmean(curve[0])), "final": float(np.nanmean(curve[-1])),
                    "final_se": float(np.nanstd(curve[-1], ddof=1) / np.sqrt(R)) if R > 1 else 0.0,
                    "needed": {str(f): demonstrations_needed(curve, f, stays=True) for f in FRACTIONS}}
    return out


def comparison_table(summaries: list[dict[str, Any]]) -> str:
    """The Markdown table of :func:`comparison_report`'s summaries."""
    pct = [f"{int(f * 100)}%" for f in FRACTIONS]
    head = ("| teacher | runs x steps | " + " | ".join(f"lambda to {p}" for p in pct) + " | "
            + " | ".join(f"value gap to {p}" for p in pct) + " | final lambda dist | final value gap |")
    lines = [head, "|---|---|" + "---|" * (2 * len(FRACTIONS) + 2)]
    for s in summaries:
        cells = []
        for key, _ in CURVES:
            for f in FRACTIONS:
                n = s[key]["needed"][str(f)]
                cells.append(str(n) if n is not None else f"> {s['steps']}")
        ld, vg = s["lambda_dist"], s["value_gap"]
        lines.append(f"| {s['label']} | {s['runs']} x {s['steps']} | " + " | ".join(cells)
                     + f" | {ld['final']:.3g} +- {ld['final_se']:.2g} (from {ld['initial']:.3g})"
                     + f" | {vg['final']:.3g} +- {vg['final_se']:.2g} (from {vg['initial']:.3g}) |")
    return "\n".join(lines)


def _figure(jobs: list[dict[str, Any]]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVES), figsize=(6 * len(CURVES), 4))
    for ax, (key, title) in zip(axes, CURVES):
        for job in jobs:
            curve = job["table"][key]
            mean = np.nanmean(curve, axis=1)
            se = np.nanstd(curve, axis=1, ddof=1) / np.sqrt(curve.shape[1]) if curve.shape[1] > 1 else 0 * mean
            t = np.arange(len(mean))
            ax.plot(t, mean, label=job["label"])
            ax.fill_between(t, mean - se, mean + se, alpha=0.2)
        ax.set_xlabel("demonstrations t")
        ax.set_title(title)
        if key == "lambda_dist":
            ax.set_yscale("log")
            # The synthetic teacher lands on lambda* (1e-16): show three decades below the start, not sixteen.
            top = max(float(np.nanmean(j["table"][key][0])) for j in jobs)
            ax.set_ylim(bottom=1e-3 * top)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def comparison_report(sweep_dir: str, *, scot: bool = True) -> dict[str, Any]:
    """Write ``table.md``, ``teachers.png`` and ``report.json`` into ``<sweep_dir>/teachers``; returns the report.

    ``scot``: also run SCOT on the jobs' world (their ``env`` section, which must agree) and put
    its table beside the sequential teachers'.
    """
    jobs = collect_jobs(sweep_dir)
    out = Path(sweep_dir) / "teachers"
    out.mkdir(parents=True, exist_ok=True)
    summaries = [_summary(j) for j in jobs]
    report: dict[str, Any] = {"sweep_dir": str(sweep_dir), "teachers": summaries}
    text = ["# Teachers compared", "", f"Sweep: `{sweep_dir}`; one job per teacher. Demonstrations needed until "
            "the mean over runs is at most the given share of its initial value and stays there to the end (`> T`: it is "
            "above at the last step).", "",
            comparison_table(summaries), ""]
    if scot:
        from ..scot import TABLE_HEADER, run_config, table_row

        envs = {json.dumps(j["config"]["env"], sort_keys=True) for j in jobs}
        if len(envs) != 1:
            raise ValueError(f"comparison: the jobs' env sections differ ({len(envs)} worlds); expected one world "
                             "for SCOT's table (or --no-scot)")
        cfg = jobs[0]["config"]
        text += ["## SCOT (batch teaching, the same world)", ""]
        try:
            summary = run_config({"env": cfg["env"], "dtype": cfg.get("dtype", "float64"),
                                  "device": cfg.get("device", "cpu")}, str(out / "scot"))
        except ValueError as err:  # e.g. a true reward that is not linear in the features: no BEC to cover
            report["scot"] = {"skipped": str(err)}
            text += [f"Not run: {err}", ""]
        else:
            report["scot"] = {k: v for k, v in summary.items() if k != "config"}
            text += [TABLE_HEADER, table_row(summary["world"], "initial", summary, summary["seconds"]), ""]
    fig = _figure(jobs)
    fig.savefig(out / "teachers.png", dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    (out / "table.md").write_text("\n".join(text))
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


class TeachersReport(Callback):
    """Hydra callback: after a ``-m`` sweep, write the teachers' comparison into ``<sweep dir>/teachers``."""

    def __init__(self, scot: bool = True) -> None:
        self.scot = bool(scot)

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = str(config.hydra.sweep.dir)
        report = comparison_report(sweep_dir, scot=self.scot)
        print(f"teachers report: {os.path.join(sweep_dir, 'teachers')} ({len(report['teachers'])} teachers)")


# The curriculum paper's names of the teachers, and its authors' value gaps at t = 200 (docs/teachers.md):
# layout 0, and the mean over their 4 layouts.
PAPER_NAMES = {"curriculum (CUR)": "Cur", "agnostic": "Agn", "assistive": "Omn", "curriculum (Cur-L)": "Cur-L"}
PAPER_GAPS = {"Cur": (0.59, 0.64), "Agn": (0.90, 0.98), "Omn": (2.49, 2.51), "Cur-L": (3.49, 3.12)}


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    return float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def curriculum_paper_report(sweep_dir: str) -> dict[str, Any]:
    """Write ``table.md``, ``curriculum_paper.png`` and ``report.json`` into ``<sweep_dir>/curriculum_paper``.

    The sweep of ``experiment=curriculum_paper``: one job per teacher and layout
    (``env.layout_seed``). The table has the value gap at the last step per teacher and layout
    (mean +- standard error over runs), over the layouts (the mean of the layouts' means +- their
    standard error), and the authors' figures; the figure the value gap against ``t`` (mean over
    runs and layouts).
    """
    jobs = collect_jobs(sweep_dir)
    out = Path(sweep_dir) / "curriculum_paper"
    out.mkdir(parents=True, exist_ok=True)
    curves: dict[str, dict[int, np.ndarray]] = {}
    for job in jobs:
        name = PAPER_NAMES.get(job["label"], job["label"])
        layout = int(job["config"]["env"].get("layout_seed", 0))
        if layout in curves.setdefault(name, {}):
            raise ValueError(f"comparison: two jobs of {name} on layout {layout} in {sweep_dir}; expected one")
        curves[name][layout] = job["table"]["value_gap"]  # (T + 1, R)
    layouts = sorted({k for c in curves.values() for k in c})
    steps = {c.shape[0] - 1 for by in curves.values() for c in by.values()}
    runs = {c.shape[1] for by in curves.values() for c in by.values()}
    T = max(steps)
    head = ("| teacher | " + " | ".join(f"layout {k}" for k in layouts) + f" | over {len(layouts)} layouts | "
            "authors, layout 0 | authors, 4 layouts |")
    lines = [head, "|---|" + "---|" * (len(layouts) + 3)]
    report: dict[str, Any] = {"sweep_dir": str(sweep_dir), "steps": sorted(steps), "runs": sorted(runs),
                              "layouts": layouts, "teachers": {}}
    for name, by in curves.items():
        cells, means = [], []
        for k in layouts:
            if k not in by:
                cells.append("-")
                continue
            m, se = _mean_se(by[k][-1])
            means.append(m)
            cells.append(f"{m:.3g} +- {se:.2g}")
        m, se = _mean_se(np.array(means))
        paper = PAPER_GAPS.get(name, (None, None))
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {m:.3g} +- {se:.2g} | "
                     + " | ".join("-" if p is None else f"{p:.2f}" for p in paper) + " |")
        report["teachers"][name] = {"label": name, "final_by_layout": dict(zip(layouts, means)), "final_mean": m,
                                    "final_se": se, "authors": paper}
    text = ["# The curriculum paper's car-driving experiment", "",
            f"Sweep: `{sweep_dir}`. Value gap `V*(P0) - V^pi_t(P0)` at t = {T}, mean +- standard error over "
            f"{'/'.join(map(str, sorted(runs)))} runs per layout; over the layouts: the mean of the layouts' means "
            "+- their standard error.", "", *lines, ""]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, by in curves.items():
        mean = np.mean([np.nanmean(c, axis=1) for c in by.values()], axis=0)
        ax.plot(np.arange(len(mean)), mean, label=name)
    ax.set_xlabel("demonstrations t")
    ax.set_title(f"value gap V*(P0) - V^pi_t(P0), mean over runs and {len(layouts)} layouts")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curriculum_paper.png", dpi=110)
    plt.close(fig)
    (out / "table.md").write_text("\n".join(text))
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


class CurriculumPaperReport(Callback):
    """Hydra callback: after ``-m experiment=curriculum_paper``, write its table and figure into
    ``<sweep dir>/curriculum_paper``."""

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = str(config.hydra.sweep.dir)
        curriculum_paper_report(sweep_dir)
        print(f"curriculum paper report: {os.path.join(sweep_dir, 'curriculum_paper', 'table.md')}")


def main(argv: list[str] | None = None) -> int:
    """``python -m torch_aitl.app.comparison <sweep dir> [--no-scot]``: the comparison of an ``experiment=teachers`` sweep."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m torch_aitl.app.comparison",
                                     description="Write the teachers' comparison of a -m experiment=teachers sweep "
                                                 "into <sweep dir>/teachers.")
    parser.add_argument("sweep_dir", help="the sweep's directory (hydra.sweep.dir)")
    parser.add_argument("--no-scot", action="store_true", help="leave out SCOT's row")
    args = parser.parse_args(argv)
    try:
        check_sweep_dir(args.sweep_dir)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    comparison_report(args.sweep_dir, scot=not args.no_scot)
    print((Path(args.sweep_dir) / "teachers" / "table.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
