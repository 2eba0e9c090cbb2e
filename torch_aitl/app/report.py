"""The paper-reproduction report: Figure 2, Figure 3 and a table from a sweep of ``train.py`` jobs.

``python train.py -m experiment=paper`` runs the sweep and, through the Hydra callback
:class:`PaperReport`, writes ``<sweep dir>/paper/``. The same report can be rebuilt from any sweep
directory with ``aitl-report <sweep dir>``.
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

__all__ = ["UnfinishedJobs", "job_status", "collect_jobs", "demonstrations_needed", "curriculum_shares",
           "paper_report", "PaperReport", "main"]

FRACTIONS = (0.5, 0.25, 0.1, 0.05)
FIG2_INIT = [0, 1, 2, 3]
FIG3_INITS = ([0], [0, 1, 2, 3], [0, 1, 2, 3, 4, 5])
FIG2_MU_TASKS = (4, 7)  # Figure 2 (b)'s probe tasks and (c)'s probe features
FIG2_FEATURES = ("grass", "HOV")
#: The columns of the jobs' metrics the report reads: Figure 2's curves and Figure 3's tasks.
COLUMNS = ("task", "lambda_dist", *(f"mu_dist_T{k}" for k in FIG2_MU_TASKS), *(f"mu_gap_{f}" for f in FIG2_FEATURES))


def _init_label(tasks) -> str:
    tasks = list(tasks)
    if not tasks:
        return "none"
    return f"T{tasks[0]}" if len(tasks) == 1 else f"T{tasks[0]}-T{tasks[-1]}"


class UnfinishedJobs(ValueError):
    """Some jobs of the sweep did not finish; the report would mix partial and whole curves."""


def job_status(job_dir: str | Path, steps: int) -> str | None:
    """``None`` when the job in ``job_dir`` finished all ``steps``, else what is missing."""
    job_dir = Path(job_dir)
    summary = job_dir / "summary.json"
    if not summary.exists():
        return "no summary.json (interrupted, failed or still running)"
    try:
        done = json.loads(summary.read_text())
    except ValueError:
        return "summary.json is not valid JSON"
    if not done.get("finished") or int(done.get("steps", -1)) != steps:
        return f"summary.json says it ran {done.get('steps')} of {steps} steps, finished={done.get('finished')}"
    return None


def collect_jobs(sweep_dir: str, *, partial: bool = False, columns=None) -> list[dict[str, Any]]:
    """Every job under ``sweep_dir``: its teacher, init_tasks, metrics table and ``unfinished`` status.

    ``columns``: only these columns of each table (default: all).

    Raises:
        UnfinishedJobs: naming every job that did not finish, unless ``partial=True`` (then those
            jobs carry ``unfinished``: what is missing, and the report marks them).
    """
    jobs, bad = [], []
    for cfg_path in sorted(Path(sweep_dir).glob("*/.hydra/config.yaml")):
        job_dir = cfg_path.parent.parent
        cfg = OmegaConf.load(cfg_path)
        status = job_status(job_dir, int(cfg.steps))
        metrics = job_dir / "metrics.csv"
        if status is not None:
            bad.append(f"{job_dir}: {status}")
        if not metrics.exists() or (status is not None and not partial):
            continue
        tables = read_metrics(str(metrics), columns)
        name = str(cfg.teacher.name)
        if name not in tables:
            continue
        jobs.append({"dir": str(job_dir), "teacher": name, "init_tasks": [int(k) for k in cfg.init_tasks],
                     "table": tables[name], "steps": int(cfg.steps), "runs": int(cfg.runs), "unfinished": status})
    if bad and not partial:
        raise UnfinishedJobs(f"{sweep_dir}: {len(bad)} job(s) did not finish, so no report was written: "
                             + "; ".join(bad) + ". Resume them (python train.py resume=<job dir>) or pass --partial")
    return jobs


def demonstrations_needed(curve: np.ndarray, fraction: float, *, stays: bool = False) -> int | None:
    """Demonstrations needed by the mean over runs of ``curve (T + 1, R)`` (e.g. ``||lambda_t - lambda*||``).

    ``stays=False`` (the paper report): the first ``t`` at which the mean is ``<= fraction`` of its
    value at ``t = 0``. ``stays=True`` (the teachers' comparison): the first ``t`` from which it stays
    there until the end of the run, since the value gap of a teacher that does not converge swings
    around (its mean can dip below 10% at step 2 and end above its start), and a first crossing
    would count that as learned. ``None``: never (first crossing) or above at the last step (stays).
    """
    mean = np.nanmean(curve, axis=1)
    below = mean <= fraction * mean[0]
    if not stays:
        hit = np.flatnonzero(below)
        return int(hit[0]) if hit.size else None
    above = np.flatnonzero(~below)
    if above.size == 0:
        return 0
    return int(above[-1]) + 1 if above[-1] + 1 < len(mean) else None


def curriculum_shares(tasks: np.ndarray, window: slice, num_tasks: int = 8) -> list[float]:
    """Share of picks per task over the steps in ``window`` (all runs)."""
    t = np.asarray(tasks)[1:][window].astype(int).ravel()
    return [float((t == k).mean()) if t.size else 0.0 for k in range(num_tasks)]


def _mark(job: dict) -> str:
    return " (UNFINISHED)" if job["unfinished"] else ""


def paper_report(sweep_dir: str, *, partial: bool = False) -> dict[str, Any]:
    """Write ``figure2.png``, ``figure3.png``, ``table.md`` and ``report.json`` into ``<sweep_dir>/paper``.

    Refuses (:class:`UnfinishedJobs`) a sweep with unfinished jobs; with ``partial=True`` their
    curves, table rows and ``report.json`` entries are marked UNFINISHED.

    After a sweep, the jobs' metrics are read from the rows in memory
    (:func:`torch_aitl.app.records.read_metrics`).
    """
    jobs = collect_jobs(sweep_dir, partial=partial, columns=COLUMNS)
    out = Path(sweep_dir) / "paper"
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"sweep_dir": str(sweep_dir), "convergence": {}, "curriculum": {}}

    fig2_jobs = {j["teacher"] + _mark(j): j for j in jobs if j["init_tasks"] == FIG2_INIT and j["teacher"] in ("assistive", "agnostic")}
    fig2 = {name: {c: j["table"][c] for c in COLUMNS if c in j["table"]} for name, j in fig2_jobs.items()}
    unfinished = [f"{j['dir']}: {j['unfinished']}" for j in jobs if j["unfinished"]]
    report["unfinished"] = unfinished
    lines = ["| teacher | " + " | ".join(f"t for {int(f * 100)}% of initial" for f in FRACTIONS) + " | final / initial |",
             "|---|" + "---|" * (len(FRACTIONS) + 1)]
    for name, tab in fig2.items():
        ld = tab["lambda_dist"]
        needed = [demonstrations_needed(ld, f) for f in FRACTIONS]
        T = ld.shape[0] - 1
        final = float(np.nanmean(ld[-1]) / np.nanmean(ld[0]))
        report["convergence"][name] = {"needed": dict(zip(map(str, FRACTIONS), needed)), "final_over_initial": final,
                                       "initial": float(np.nanmean(ld[0])), "runs": int(ld.shape[1]), "steps": T}
        cells = [str(n) if n is not None else f"> {T}" for n in needed]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {final:.3g} |")
    figures = []
    if fig2:
        figures.append({"kind": "convergence", "tables": fig2, "mu_tasks": FIG2_MU_TASKS, "features": FIG2_FEATURES,
                        "path": str(out / "figure2.png"), "dpi": 110})

    fig3 = {}
    lines += ["", "| initial skills | top tasks, steps 1-20 | top tasks, all steps |", "|---|---|---|"]
    for init in FIG3_INITS:
        match = [j for j in jobs if j["teacher"] == "assistive" and j["init_tasks"] == init]
        if not match:
            continue
        tasks = np.asarray(match[0]["table"]["task"])
        label = f"initial skills {_init_label(init)}{_mark(match[0])}"
        fig3[label] = tasks
        early, overall = curriculum_shares(tasks, slice(0, 20)), curriculum_shares(tasks, slice(None))
        report["curriculum"][_init_label(init)] = {"first_20": early, "all": overall,
                                                   **({"unfinished": match[0]["unfinished"]} if match[0]["unfinished"] else {})}

        def top(sh):
            order = np.argsort(sh)[::-1][:3]
            return ", ".join(f"T{k} {sh[k]:.0%}" for k in order if sh[k] > 0)

        lines.append(f"| {_init_label(init)}{_mark(match[0])} | {top(early)} | {top(overall)} |")
    if fig3:
        figures.append({"kind": "curriculum", "task_tables": fig3, "num_tasks": 8, "path": str(out / "figure3.png"),
                        "dpi": 110})
    _draw(figures)
    if unfinished:
        lines = ["**UNFINISHED jobs: their rows are partial runs, not results:**", *[f"- {u}" for u in unfinished], "", *lines]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def _draw(requests: list[dict[str, Any]]) -> None:
    """Draw the figures (:func:`torch_aitl.app.plots.draw` requests)."""
    if requests:
        from .plots import draw

        for r in requests:
            draw(r)


class PaperReport(Callback):
    """Hydra callback: after a ``-m`` sweep, build the paper report in ``<sweep dir>/paper``."""

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = str(config.hydra.sweep.dir)
        report = paper_report(sweep_dir)
        print(f"paper report: {os.path.join(sweep_dir, 'paper')} ({len(report['convergence'])} convergence curves, "
              f"{len(report['curriculum'])} curricula)")


def main(argv: list[str] | None = None) -> int:
    """``aitl-report <sweep dir> [--partial]``: the paper report of a finished ``-m experiment=paper`` sweep."""
    import argparse

    parser = argparse.ArgumentParser(prog="aitl-report", description="Write the paper report (figure2.png, "
                                     "figure3.png, table.md, report.json) of a -m experiment=paper sweep into <sweep dir>/paper.")
    parser.add_argument("sweep_dir", help="the sweep's directory (hydra.sweep.dir)")
    parser.add_argument("--partial", action="store_true", help="report unfinished jobs too, marked UNFINISHED")
    args = parser.parse_args(argv)
    try:
        paper_report(args.sweep_dir, partial=args.partial)
    except UnfinishedJobs as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print((Path(args.sweep_dir) / "paper" / "table.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
