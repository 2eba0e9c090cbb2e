"""Where ``method="auto"`` switches from a dense LU to splu on MDPs with cycles: ``python -m benchmarks.auto_thresholds``.

Soft VI + feature expectations (d = 8, gamma 0.99, float64) on ``make_gridworld(n)`` with both
linear solvers, alternating repeat by repeat, medians; and how far apart their ``mu`` are.
``torch_aitl.evaluation.AUTO_DENSE_STATES`` is where the dense column stops winning
(docs/solvers.md, ``method="auto"``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from torch_aitl.envs.gridworld import make_gridworld
from torch_aitl.evaluation import feature_expectations
from torch_aitl.planning import soft_value_iteration


def _timed(mdp, r, method: str):
    t0 = time.perf_counter()
    sv = soft_value_iteration(mdp, r, linear_method=method)
    mu = feature_expectations(mdp, sv.policy, method=method)
    return time.perf_counter() - t0, mu


def main(argv=None) -> list[tuple[int, float, float, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sides", default="8,12,16,20,24,30", help="grid sides, comma-separated")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    print("| states | dense | splu | max abs difference of mu |")
    print("|---|---|---|---|")
    for n in (int(x) for x in args.sides.split(",")):
        mdp = make_gridworld(n, gamma=0.99, seed=0).mdp
        r = mdp.features_masked @ torch.linspace(-1, 1, mdp.num_features, dtype=mdp.dtype)
        runs: dict[str, list] = {"dense": [], "splu": []}
        for _ in range(args.repeats):
            for method in runs:
                runs[method].append(_timed(mdp, r, method))
        dense, splu = (1000 * statistics.median(t for t, _ in runs[m]) for m in ("dense", "splu"))
        diff = float((runs["dense"][0][1] - runs["splu"][0][1]).abs().max())
        rows.append((n * n, dense, splu, diff))
        print(f"| {n * n} | {dense:.1f} ms | {splu:.1f} ms | {diff:.0e} |")
    return rows


if __name__ == "__main__":
    main()
