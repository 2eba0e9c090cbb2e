"""SCOT on the car world: the teaching set's size and the batch MCE-IRL learner it gives, against random sets.

For each layout seed and each candidate pool (``initial``: rollouts from the lanes' start cells;
``all``: from every non-terminal cell), prints one row of a Markdown table: the half-spaces
(raw / unique / irredundant), the pool and SCOT set sizes, and for the learner fitted on the SCOT
set and on ``--random-sets`` random sets of the same size (mean +- std): the fraction of
non-terminal states where its greedy action is not expert-optimal, and its value gap
``V*(P0) - V^{pi_lambda}(P0)`` under the true reward.

    python scripts/scot_car.py [--layouts 0 1 2] [--per-start 1] [--random-sets 10] [--slip 0] [--iters 1000]

(One world at a time, on any world of the env config group: ``aitl-scot``.)
"""

from __future__ import annotations

import argparse
import time

import torch

from torch_aitl.envs.car_world import make_car_world
from torch_aitl.scot import TABLE_HEADER, scot_experiment, table_row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layouts", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--per-start", type=int, default=1)
    ap.add_argument("--random-sets", type=int, default=10)
    ap.add_argument("--slip", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iters", type=int, default=1000, help="projected-gradient steps of each learner fit")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(TABLE_HEADER)
    for layout in args.layouts:
        world = make_car_world(layout, slip=args.slip)
        for starts in ("initial", "all"):
            t0 = time.perf_counter()
            out = scot_experiment(world.mdp, world.true_weights, starts=starts, per_start=args.per_start,
                                  random_sets=args.random_sets, seed=args.seed, learner_iters=args.iters)
            print(table_row(str(layout), starts, out, time.perf_counter() - t0))

if __name__ == "__main__":
    main()
