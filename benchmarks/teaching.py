"""Teaching a learner on gridworlds with cycles, with and without kept factorisations: ``python -m benchmarks.teaching``.

The experiment of ``train.py env=npz ... teacher=assistive runs=30``: a slippery gridworld
(``make_gridworld(n, num_features=6, seed=0)``, true weights ``linspace(-1, 1, 6)``, five tasks of
one start state each), 30 runs, the assistive teacher. For every size and discount, two methods
in one invocation, each in its own process (its own peak memory):

* ``cold``: the learner keeps nothing but its values (``reuse=False``): every refresh is soft
  policy iteration from the extrapolated values, a fresh factorisation per Newton step, and
  ``mu`` from one more (the method before kept factorisations);
* ``warm``: the default (``reuse=True``): where the solver plan keeps factorisations (dense LU),
  the last refresh's carry the next one's Newton steps, and each refresh ends by factorising its
  final policy for ``mu`` (``torch_aitl.learners.policy_stats``);
* ``always`` (``reuse="always"``): the same with SuperLU factorisations kept too.

Printed: the teaching loop's seconds (``Experiment.run``, like ``loop_seconds`` of
``summary.json``), per step, the loop extrapolated to 300 steps where fewer were run, the peak
RSS of the process, and how far the two methods' final parameters are apart.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make_npz(path: str, n: int, gamma: float) -> None:
    """The benchmark's gridworld as an ``.npz`` for ``env=npz``."""
    from torch_aitl.envs.gridworld import make_gridworld
    from torch_aitl.mdp_io import save_mdp

    w = make_gridworld(n, num_features=6, gamma=gamma, seed=0)
    save_mdp(path, w.mdp)
    arrays = dict(np.load(path))
    tasks = np.linspace(0, w.mdp.num_states - 1, 5).round().astype(np.int64)
    np.savez(path, **arrays, true_weights=np.linspace(-1, 1, 6), tasks=tasks)


def worker(path: str, steps: int, method: str, teacher: str) -> dict:
    """One run of the experiment in this process: loop seconds, peak RSS and the final parameters."""
    from torch_aitl.experiment import build_experiment

    torch.set_num_threads(1)
    # learner.eta=0.5, the step the measurements in docs/performance.md were made with (the default,
    # auto, scales it to each MDP; the solvers' work per step does not depend on it).
    cfg = {"env": {"name": "npz", "path": path}, "teacher": {"name": teacher}, "steps": steps, "runs": 30,
           "learner": {"eta": 0.5},
           "logging": {"figures": False, "tensorboard": False, "progress": False}}
    exp = build_experiment(cfg)
    exp.learner.reuse = {"cold": False, "warm": True, "always": "always"}[method]
    t0 = time.perf_counter()
    exp.run()
    loop = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"loop": loop, "peak": peak, "lam": exp.learner.params.tolist()}


def _spawn(path: str, steps: int, method: str, teacher: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "benchmarks.teaching", "--worker", path, str(steps), method, teacher],
                         cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10,30,100", help="grid sides, comma-separated")
    parser.add_argument("--gammas", default="0.9,0.99", help="discounts, comma-separated")
    parser.add_argument("--steps", default="300,300,5", help="teaching steps per size (one, or one per size)")
    parser.add_argument("--methods", default="cold,warm", help="of cold, warm, always (comma-separated)")
    parser.add_argument("--teacher", default="assistive")
    parser.add_argument("--worker", nargs=4, metavar=("NPZ", "STEPS", "METHOD", "TEACHER"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        path, steps, method, teacher = args.worker
        print(json.dumps(worker(path, int(steps), method, teacher)))
        return []
    sizes = [int(x) for x in args.sizes.split(",")]
    steps = [int(x) for x in args.steps.split(",")]
    steps = steps * len(sizes) if len(steps) == 1 else steps
    if len(steps) != len(sizes):
        parser.error(f"--steps: expected one value or one per size ({len(sizes)}), got {args.steps!r}")
    methods = args.methods.split(",")
    rows = []
    print(f"| grid | gamma | steps | method | loop | per step | 300 steps | peak RSS | max abs difference of lambda |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for n, T in zip(sizes, steps):
            for gamma in (float(g) for g in args.gammas.split(",")):
                path = os.path.join(tmp, f"g{n}_{gamma}.npz")
                make_npz(path, n, gamma)
                got = {m: _spawn(path, T, m, args.teacher) for m in methods}
                lams = [torch.tensor(g["lam"]) for g in got.values()]
                diff = float((lams[0] - lams[-1]).abs().max())
                for m, g in got.items():
                    per = g["loop"] / T
                    row = {"n": n, "gamma": gamma, "steps": T, "method": m, "loop": g["loop"], "per_step": per,
                           "peak": g["peak"], "diff": diff}
                    rows.append(row)
                    full = f"{g['loop']:.2f} s" if T == 300 else f"~{300 * per:.0f} s (extrapolated)"
                    print(f"| {n} x {n} | {gamma} | {T} | {m} | {g['loop']:.2f} s | {1000 * per:.1f} ms | {full} | "
                          f"{g['peak'] / 2**20:.0f} MiB | {diff:.0e} |", flush=True)
    return rows


if __name__ == "__main__":
    main()
