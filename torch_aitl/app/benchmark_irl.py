"""``python -m torch_aitl.app.benchmark_irl``: EVD against the number of demonstrations on ObjectWorld and
BinaryWorld, linear MCE-IRL against neural rewards (docs/irl-benchmarks.md).

The computation is :func:`torch_aitl.irl_benchmark.run_benchmark`; this command runs it for each
world and writes into ``--out``:

* ``table.md``: mean EVD and its standard error over seeds, per world, model and demonstration
  count, on the training world and on the transfer worlds, and each fit's time;
* ``evd.png``: the same as curves;
* ``rewards.png``: the true reward of seed 0's training world beside each model's fitted reward
  with the most demonstrations (matplotlib, imported only to draw).

With ``--teaching`` it runs :func:`torch_aitl.irl_benchmark.teaching_curves` instead (an MLP
learner taught on ObjectWorld by the assistive, agnostic and curriculum teachers) and writes
``teaching.md``: per teacher, the EVD after the last demonstration and how many demonstrations
each run needed to reach each ``--levels`` EVD.
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time
from typing import Sequence

import torch

from ..irl_benchmark import TEACHERS, BenchmarkResult, TeachingResult, demos_to_reach, run_benchmark, summarise, teaching_curves

__all__ = ["DEFAULT_MODELS", "format_table", "format_teaching", "draw_evd", "draw_rewards", "main"]

#: The models each world is benchmarked with by default (the convolutional reward suits BinaryWorld's 3 x 3 rule).
DEFAULT_MODELS = {"objectworld": ("linear", "mlp"), "binaryworld": ("linear", "mlp", "conv", "conv_cell")}


def format_table(results: Sequence[BenchmarkResult]) -> str:
    """Markdown: one table per world, rows the demonstration counts, ``mean ± s.e.`` per model and split."""
    lines = []
    for res in results:
        models = list(res.train)
        lines += [f"### {res.world} ({res.grid_shape[0]} x {res.grid_shape[1]}, {len(res.seeds)} seeds)", "",
                  "| demos | " + " | ".join(f"{m} train | {m} transfer" for m in models) + " |",
                  "|---:|" + "---:|---:|" * len(models)]
        stats = {m: (summarise(res.train[m]), summarise(res.transfer[m]) if m in res.transfer else None) for m in models}
        for i, n in enumerate(res.demos):
            cells = []
            for m in models:
                (tm, ts), tr = stats[m]
                cells.append(f"{tm[i]:.3f} ± {ts[i]:.3f}")
                cells.append("-" if tr is None else f"{tr[0][i]:.3f} ± {tr[1][i]:.3f}")
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
        lines += ["", "fit + EVD time: " + ", ".join(f"{m} {s:.1f} s" for m, s in res.seconds.items()), ""]
    return "\n".join(lines)


def format_teaching(res: TeachingResult, levels: Sequence[float]) -> str:
    """Markdown: per teacher, the final EVD (mean ± s.e. over runs) and, per level, the median number
    of demonstrations the runs needed to reach it, with how many runs did within the budget."""
    head = "| teacher | EVD at start | EVD after {} demos | ".format(int(res.steps[-1])) + " | ".join(
        f"demos to EVD <= {lv:g} (median; runs reaching it)" for lv in levels) + " |"
    lines = [head, "|---|---:|---:|" + "---:|" * len(levels)]
    for name, evd in res.evd.items():
        end_mean, end_se = summarise(evd[-1].unsqueeze(-1))
        cells = [f"{float(evd[0].mean()):.3f}", f"{float(end_mean):.3f} ± {float(end_se):.3f}"]
        for lv in levels:
            need = demos_to_reach(evd, res.steps, lv)
            ok = need[need >= 0]
            med = "never" if not len(ok) else f"{float(ok.double().median()):.0f}"
            cells.append(f"{med} ({len(ok)}/{len(need)})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if res.target_evd is not None:
        lines += ["", f"EVD of the teaching target R_theta* (the batch fit to the expert): {res.target_evd:.3f}"]
    return "\n".join(lines) + "\n"


def draw_evd(path: str, results: Sequence[BenchmarkResult]) -> str:
    """EVD (mean ± s.e.) against demonstrations, one panel per world and split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 2, figsize=(9, 3.2 * len(results)), squeeze=False)
    for row, res in zip(axes, results):
        for ax, (split, data) in zip(row, (("train", res.train), ("transfer", res.transfer))):
            for m, x in data.items():
                mean, se = summarise(x)
                ax.errorbar(res.demos, mean.numpy(), yerr=se.numpy(), marker="o", capsize=3, label=m)
            ax.set_xscale("log", base=2)
            ax.set_xlabel("demonstrations")
            ax.set_ylabel("EVD")
            ax.set_title(f"{res.world}: {split}")
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def draw_rewards(path: str, results: Sequence[BenchmarkResult]) -> str:
    """Seed 0's true reward and every model's fitted reward with the most demonstrations, on the grid
    (each map minus its median, on a colour scale symmetric about 0: red above, blue below)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 1 + max(len(r.rewards) for r in results)
    fig, axes = plt.subplots(len(results), cols, figsize=(2.8 * cols, 2.8 * len(results)), squeeze=False)
    for row, res in zip(axes, results):
        maps = [("true", res.true_rewards[0])] + [(f"{m} ({res.demos[-1]} demos)", r[0, -1]) for m, r in res.rewards.items()]
        for ax, (title, r) in zip(row, maps):
            r = r - r.median()  # a constant shift changes no policy: centre each map, 0 white
            top = float(r.abs().max()) or 1.0
            ax.imshow(r.reshape(res.grid_shape).numpy(), cmap="RdBu_r", vmin=-top, vmax=top)
            ax.set_title(f"{res.world}: {title}", fontsize=8)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
        for ax in row[len(maps):]:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> list[BenchmarkResult]:
    """Parse the command line, run the benchmark, write the outputs; returns the results."""
    d = {k: v.default for k, v in inspect.signature(run_benchmark).parameters.items()}
    p = argparse.ArgumentParser(prog="python -m torch_aitl.app.benchmark_irl", description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds", nargs="+", default=list(DEFAULT_MODELS), choices=list(DEFAULT_MODELS))
    p.add_argument("--models", nargs="+", default=None, help="reward models for every world (default: per world)")
    p.add_argument("--size", type=int, default=d["size"], help="grid side")
    p.add_argument("--seeds", type=int, default=len(d["seeds"]), help="training worlds (and demonstration draws)")
    p.add_argument("--demos", type=int, nargs="+", default=list(d["demos"]))
    p.add_argument("--horizon", type=int, default=d["horizon"], help="steps per demonstration")
    p.add_argument("--transfer", type=int, default=d["transfer"], help="transfer worlds per seed")
    p.add_argument("--iters", type=int, default=d["iters"], help="Adam steps per fit")
    p.add_argument("--lr", type=float, default=d["lr"], help="Adam step size")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--out", default="outputs/irl_benchmark", help="output directory")
    p.add_argument("--no-figures", action="store_true", help="write table.md only")
    t = {k: v.default for k, v in inspect.signature(teaching_curves).parameters.items()}
    p.add_argument("--teaching", action="store_true", help="the teaching table instead (teaching.md)")
    p.add_argument("--teach-size", type=int, default=t["size"], help="teaching: ObjectWorld side")
    p.add_argument("--teach-objects", type=int, default=t["num_objects"], help="teaching: objects")
    p.add_argument("--teach-steps", type=int, default=t["steps"], help="teaching: demonstrations per run")
    p.add_argument("--teach-runs", type=int, default=t["runs"], help="teaching: runs per teacher")
    p.add_argument("--teachers", nargs="+", default=list(TEACHERS))
    p.add_argument("--levels", type=float, nargs="+", default=[2.0, 1.0, 0.5], help="teaching: EVD levels to reach")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    os.makedirs(a.out, exist_ok=True)
    if a.teaching:
        try:
            res = teaching_curves(size=a.teach_size, num_objects=a.teach_objects, teachers=a.teachers,
                                  steps=a.teach_steps, runs=a.teach_runs)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
        with open(os.path.join(a.out, "teaching.md"), "w") as f:
            f.write(f"MLP learner on ObjectWorld {a.teach_size} x {a.teach_size} ({a.teach_objects} objects), "
                    f"{a.teach_runs} runs per teacher; {res.seconds:.0f} s\n\n" + format_teaching(res, a.levels))
        print(f"teaching: {res.seconds:.0f} s; outputs: {a.out}")
        return [res]
    results = []
    start = time.perf_counter()
    for world in a.worlds:
        try:
            res = run_benchmark(world, size=a.size, seeds=range(a.seeds), demos=a.demos,
                                models=a.models or DEFAULT_MODELS[world], horizon=a.horizon, transfer=a.transfer,
                                iters=a.iters, lr=a.lr)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
        results.append(res)
        print(f"{world}: " + ", ".join(f"{m} {s:.1f} s" for m, s in res.seconds.items()), flush=True)
    total = time.perf_counter() - start
    settings = (f"size {a.size}, seeds {a.seeds}, demos {a.demos}, horizon {a.horizon}, transfer worlds "
                f"{a.transfer}, Adam {a.iters} steps of {a.lr}; total {total:.0f} s")
    with open(os.path.join(a.out, "table.md"), "w") as f:
        f.write(f"EVD (mean ± standard error over seeds). {settings}\n\n" + format_table(results))
    if not a.no_figures:
        draw_evd(os.path.join(a.out, "evd.png"), results)
        draw_rewards(os.path.join(a.out, "rewards.png"), results)
    print(f"total {total:.0f} s; outputs: {a.out}")
    return results


if __name__ == "__main__":
    main()
