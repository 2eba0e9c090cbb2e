"""What not knowing the learner costs: the assistive teacher with limited feedback against the omniscient one.

Builds the omniscient assistive teacher and ``teacher.feedback=rollouts`` for every ``--rollouts``
value, all on the same world, target and initial learner (``build_experiments``), runs them as
one batched program (``run_batched``) and prints a Markdown table: the demonstrations needed until
the mean over runs of ``||lambda_t - lambda*||`` and of the value gap is at most 50%, 25% and 10%
of its initial value, the final values, and the teacher's final ``eta_hat`` (the learner's eta is
``learner.eta``) and estimation error ``||lambda_hat - lambda_T||`` (read from the learner after the
run, for the table only). ``--set key=value`` (repeatable) overrides the config of every experiment.

    python scripts/feedback_cost.py [--runs 30] [--steps 300] [--rollouts 1 4 16 64] [--json out.json] [--set learner.eta=0.2]
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import yaml

from torch_aitl.app.comparison import FRACTIONS, demonstrations_needed
from torch_aitl.experiment import build_experiments, run_batched


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _override(spec: str) -> dict:
    key, _, value = spec.partition("=")
    node: dict = {}
    cur = node
    parts = key.split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = yaml.safe_load(value)
    return node


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rollouts", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--json", default=None, help="also write the numbers here")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="a config override, e.g. learner.eta=0.2")
    args = ap.parse_args()
    torch.set_num_threads(1)
    base = {"runs": args.runs, "steps": args.steps, "seed": args.seed}
    for spec in args.overrides:
        base = _merge(base, _override(spec))
    teachers = [("assistive (omniscient)", {"name": "assistive"})] + [
        (f"limited feedback, rollouts={n}", {"name": "assistive", "feedback": "rollouts", "rollouts": n})
        for n in args.rollouts]
    cfgs = [_merge(base, {"teacher": t}) for _, t in teachers]
    t0 = time.perf_counter()
    exps = build_experiments(cfgs)
    hists = run_batched(exps)
    seconds = time.perf_counter() - t0
    pct = [f"{int(f * 100)}%" for f in FRACTIONS]
    print(f"{args.runs} runs x {args.steps} steps, seed {args.seed}, overrides {args.overrides or 'none'}; "
          f"one batched program, {seconds:.0f} s")
    print("| teacher | " + " | ".join(f"lambda to {p}" for p in pct) + " | "
          + " | ".join(f"value gap to {p}" for p in pct)
          + " | final lambda dist | final value gap | final eta_hat | final lambda_hat error |")
    print("|---|" + "---|" * (2 * len(FRACTIONS) + 4))
    rows = []
    for (name, _), exp, hist in zip(teachers, exps, hists):
        st = {k: v.cpu().numpy() for k, v in hist.stacked().items()}
        cells, row = [], {"teacher": name}
        for key in ("lambda_dist", "value_gap"):
            needed = [demonstrations_needed(st[key], f) for f in FRACTIONS]
            row[key] = {"needed": dict(zip(map(str, FRACTIONS), needed)), "final": float(st[key][-1].mean()),
                        "initial": float(st[key][0].mean())}
            cells += [str(n) if n is not None else f"> {args.steps}" for n in needed]
        eta = hist.extras.get("eta_hat")
        row["eta_hat"] = float(eta[-1].mean()) if eta else None
        row["eta"] = exp.learner.eta
        lam_hat = getattr(exp.teacher, "lam_hat", None)
        row["lambda_hat_error"] = None if lam_hat is None else float((lam_hat - exp.learner.params).norm(dim=-1).mean())
        rows.append(row)
        eta_cell = f"{row['eta_hat']:.3f} (eta {exp.learner.eta:g})" if eta else "-"
        err_cell = "-" if lam_hat is None else f"{row['lambda_hat_error']:.3g}"
        print(f"| {name} | " + " | ".join(cells) + f" | {row['lambda_dist']['final']:.3g} | "
              f"{row['value_gap']['final']:.3g} | {eta_cell} | {err_cell} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "seconds": seconds, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
