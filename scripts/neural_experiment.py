"""The experiment of README, Neural reward features: linear vs MLP reward learners, assistive vs agnostic teachers,
on the carpool car world whose true reward is not linear in the features (env=car_nonlinear).

    python scripts/neural_experiment.py                         # 10 runs x 300 steps -> docs/figures
    python scripts/neural_experiment.py --runs 4 --steps 100 --out /tmp/neural
    python scripts/neural_experiment.py --seed 1 --out /tmp/neural ++reward.init_seed=1   # + Hydra overrides

Each curve is the Hydra config ``experiment=neural`` with ``reward=...`` and ``teacher=...``
overrides (the same as ``python train.py experiment=neural reward=mlp teacher=agnostic``), so a
single curve can also be run, logged and resumed with ``train.py``. Writes ``neural_summary.json``,
``neural_summary.md`` and the figures ``neural_value.png``, ``neural_teaching.png`` and
``neural_curriculum.png`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from torch_aitl.app.config import compose  # noqa: E402
from torch_aitl.config import validate  # noqa: E402
from torch_aitl.evaluation import policy_value  # noqa: E402
from torch_aitl.experiment import build_experiment  # noqa: E402

# (label, Hydra overrides). agnostic.yaml sets eta_t = eta / sqrt(t) (Theorem 1); the last setting
# gives the agnostic teacher the assistive teacher's constant step as well.
SETTINGS = [
    ("linear / assistive", ["reward=linear", "teacher=assistive"]),
    ("linear / agnostic", ["reward=linear", "teacher=agnostic"]),
    ("MLP / assistive", ["reward=mlp", "teacher=assistive"]),
    ("MLP / agnostic", ["reward=mlp", "teacher=agnostic"]),
    ("MLP / agnostic, constant eta", ["reward=mlp", "teacher=agnostic", "learner.schedule=constant"]),
]
PROBE_TASK = 7  # the carpool lane, where the reward is not linear


def run_setting(overrides: list[str]) -> dict:
    cfg = compose(["experiment=neural", *overrides])
    validate(cfg)
    t0 = time.perf_counter()
    exp = build_experiment(cfg)
    mdp, tgt = exp.world.mdp, exp.target
    s7 = int(exp.world.start_states[PROBE_TASK])
    gap_probe = []
    hist = exp.run(lambda t, row: gap_probe.append(tgt.expert_value[s7] - exp.learner.stats.value[:, s7]))
    h = {k: v.numpy() for k, v in hist.stacked().items()}
    h[f"value_gap_T{PROBE_TASK}"] = torch.stack(gap_probe).numpy()
    starts = exp.world.start_states
    h["value_gap_per_task_end"] = (tgt.expert_value[starts] - exp.learner.stats.value[:, starts]).mean(0).tolist()
    # The best this reward class can do: the soft-optimal policy of its batch MCE-IRL fit (lambda* / theta*).
    v_star = policy_value(mdp, tgt.pi_star, tgt.true_reward)
    h["optimum_value_gap"] = float((tgt.expert_value - v_star) @ mdp.initial)
    h[f"optimum_value_gap_T{PROBE_TASK}"] = float(tgt.expert_value[s7] - v_star[s7])
    h["expert_value"] = float(tgt.expert_value @ mdp.initial)
    h[f"expert_value_T{PROBE_TASK}"] = float(tgt.expert_value[s7])
    h["seconds"] = time.perf_counter() - t0
    h["num_params"] = int(exp.learner.params.shape[1])
    h["runs"], h["steps"], h["seed"] = exp.runs, exp.steps, int(cfg.seed)
    return h


def steps_to(curve: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Per run: the first step t with ``curve[t, r] <= level[r]`` (``-1``: never)."""
    hit = curve <= level[None, :]
    return np.where(hit.any(0), hit.argmax(0), -1)


def figures(results: dict, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torch_aitl.app.plots import _band, curriculum_figure

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for i, (label, h) in enumerate(results.items()):
        style = "-" if "assistive" in label else ("--" if "constant" not in label else ":")
        for ax, key in zip(axes, ("value_gap", f"value_gap_T{PROBE_TASK}")):
            _band(ax, h[key], label, color=f"C{i}", linestyle=style)
    for j, cls in enumerate(("linear", "MLP")):
        h = next(v for k, v in results.items() if k.startswith(cls))
        for ax, key in zip(axes, ("optimum_value_gap", f"optimum_value_gap_T{PROBE_TASK}")):
            ax.axhline(h[key], color="k", alpha=0.5, linestyle=(0, (1, 3 + 3 * j)), label=f"{cls}: batch optimum")
    axes[0].set(title=r"(a) value gap $V^{\pi^E} - V^{\pi_t}$ (true reward, mean over $P_0$)", xlabel="t (demonstrations)")
    axes[1].set(title=f"(b) value gap on T{PROBE_TASK} (the carpool lane)", xlabel="t (demonstrations)")
    for ax in axes:
        ax.axhline(0, color="k", linewidth=0.5)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "neural_value.png"), dpi=110)
    plt.close(fig)

    mlp = {k: v for k, v in results.items() if k.startswith("MLP")}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for i, (label, h) in enumerate(mlp.items()):
        for ax, key in zip(axes, ("reward_dist_id", "lambda_dist", "reward_dist")):
            _band(ax, h[key], label, color=f"C{i + 2}")
    axes[0].set(title=r"(a) $\|P(R_{\theta_t} - R_{\theta^*})\|$: reward distance, policy-invariant part removed",
                xlabel="t (demonstrations)")
    axes[1].set(title=r"(b) $\|\theta_t - \theta^*\|$ (parameter space)", xlabel="t (demonstrations)")
    axes[2].set(title=r"(c) $\|R_{\theta_t} - R_{\theta^*}\|$ (raw, over states)", xlabel="t (demonstrations)")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "neural_teaching.png"), dpi=110)
    plt.close(fig)

    tasks = {f"{k} (initial skills T0-T3)": v["task"] for k, v in results.items() if k.endswith("assistive")}
    fig = curriculum_figure(tasks, num_tasks=8)
    fig.savefig(os.path.join(out, "neural_curriculum.png"), dpi=110)
    plt.close(fig)


def summarise(results: dict) -> tuple[dict, str]:
    summary, lines = {}, []
    lines.append("| setting | params | value gap t=0 | value gap t=T | T7 value gap t=T | batch optimum (P0 / T7) | "
                 "reward_dist_id t=0 -> t=T | steps to halve reward_dist_id (median, reached) |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for label, h in results.items():
        vg, v7 = h["value_gap"], h[f"value_gap_T{PROBE_TASK}"]
        row = {
            "runs": h["runs"], "steps": h["steps"], "seed": h["seed"], "num_params": h["num_params"],
            "seconds": round(h["seconds"], 1),
            "value_gap_start": float(vg[0].mean()), "value_gap_end": float(vg[-1].mean()),
            f"value_gap_T{PROBE_TASK}_start": float(v7[0].mean()),
            "value_gap_end_se": float(vg[-1].std(ddof=1) / np.sqrt(vg.shape[1])) if vg.shape[1] > 1 else 0.0,
            f"value_gap_T{PROBE_TASK}_end": float(v7[-1].mean()),
            "optimum_value_gap": h["optimum_value_gap"], f"optimum_value_gap_T{PROBE_TASK}": h[f"optimum_value_gap_T{PROBE_TASK}"],
            "expert_value": h["expert_value"], f"expert_value_T{PROBE_TASK}": h[f"expert_value_T{PROBE_TASK}"],
            "value_gap_per_task_end": [round(v, 5) for v in h["value_gap_per_task_end"]],
        }
        reach = "-"
        ident = "-"
        if "reward_dist_id" in h:
            d = h["reward_dist_id"]
            hits = steps_to(d, 0.5 * d[0])
            ok = hits[hits >= 0]
            row.update({"reward_dist_id_start": float(d[0].mean()), "reward_dist_id_end": float(d[-1].mean()),
                        "lambda_dist_start": float(h["lambda_dist"][0].mean()),
                        "lambda_dist_end": float(h["lambda_dist"][-1].mean()),
                        "steps_to_halve_reward_dist_id": hits.tolist()})
            reach = f"{int(np.median(ok)) if ok.size else '-'} ({ok.size}/{hits.size})"
            ident = f"{d[0].mean():.2f} -> {d[-1].mean():.2f}"
        summary[label] = row
        lines.append(
            f"| {label} | {h['num_params']} | {vg[0].mean():.4f} | {vg[-1].mean():.4f} +- {row['value_gap_end_se']:.4f} | "
            f"{v7[-1].mean():.4f} | {h['optimum_value_gap']:.4f} / {h[f'optimum_value_gap_T{PROBE_TASK}']:.4f} | "
            f"{ident} | {reach} |"
        )
    return summary, "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "figures"))
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for every setting, e.g. reward.init_seed=1")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    common = [f"runs={args.runs}", f"steps={args.steps}", f"seed={args.seed}", *args.overrides]
    results = {}
    for label, overrides in SETTINGS:
        results[label] = run_setting(overrides + common)
        print(f"{label}: {results[label]['seconds']:.1f}s", flush=True)
    summary, table = summarise(results)
    figures(results, args.out)
    with open(os.path.join(args.out, "neural_summary.json"), "w") as f:
        json.dump({"command": " ".join(sys.argv), **summary}, f, indent=2)
    with open(os.path.join(args.out, "neural_summary.md"), "w") as f:
        f.write(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
