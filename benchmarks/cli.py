"""End-to-end wall time of the command line: ``python -m benchmarks.cli`` (``--repeats N``, ``--baseline DIR``).

Each command runs as a fresh process in a scratch directory (so Hydra's outputs go there), and
the table gives the median wall time over the repeats, with ``python -c "import torch"`` as the
floor that no run can go below. ``--baseline DIR`` also times the same commands with another
source tree (e.g. ``git worktree add /tmp/main main``, or ``git archive main | tar -x -C DIR``):
each repeat times every command once (and each tree in turn), so that the floor, the runs and
both trees see the same load, and the table gives both medians; with the floor among the
commands, each run's time above ``import torch`` is also given as the median of the differences
within a repeat. The CPU column is the median of user + system seconds of the command and the
processes it waited for (the figure worker among them): less sensitive to a busy machine than
the wall time, but a sum over processes, not a duration.
Timings on a shared machine are noisy: compare numbers taken in the same invocation only; the
load average is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

__all__ = ["COMMANDS", "time_command", "main"]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: name -> arguments after ``python``; ``{train}`` is the tree's train.py.
COMMANDS = {
    "import torch (floor)": ["-c", "import torch"],
    "import torch, hydra (floor)": ["-c", "import torch, hydra.main"],
    "train.py teacher=assistive": ["{train}", "teacher=assistive", "logging.progress=false"],
    "train.py teacher=assistive logging.figures=false": ["{train}", "teacher=assistive", "logging.progress=false",
                                                         "logging.figures=false"],
    "train.py -m teacher=assistive,agnostic": ["{train}", "-m", "teacher=assistive,agnostic", "logging.progress=false"],
    "train.py -m experiment=paper": ["{train}", "-m", "experiment=paper", "logging.progress=false"],
}


def time_command(args: list[str], *, root: str = ROOT, repeats: int = 1, cpu: list[float] | None = None) -> list[float]:
    """Wall seconds of ``python <args>`` (``{train}``: ``root``'s train.py) run ``repeats`` times, each in a
    fresh scratch directory with ``root`` on ``PYTHONPATH``. ``cpu``, if given, gets each run's CPU
    seconds (user + system, of the command and every process it waited for: the figure worker too)."""
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    args = [a.replace("{train}", os.path.join(root, "train.py")) for a in args]
    times = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, *args], cwd=tmp, env=env, capture_output=True, text=True)
            times.append(time.perf_counter() - t0)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if cpu is not None:
            cpu.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
        if res.returncode != 0:
            raise RuntimeError(f"{' '.join(args)} exited {res.returncode}:\n{res.stderr[-2000:]}")
    return times


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="runs per command (the median is reported)")
    parser.add_argument("--only", nargs="*", default=None, help="substrings of the command names to run")
    parser.add_argument("--baseline", default=None, help="another source tree to time the same commands with")
    args = parser.parse_args(argv)
    trees = [("this tree", ROOT)] + ([("baseline", os.path.abspath(args.baseline))] if args.baseline else [])
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} CPUs)")
    if args.baseline:
        print("| command | baseline median s | this tree median s | baseline min-max | this tree min-max | "
              "baseline CPU s | this tree CPU s | repeats |\n|---|---|---|---|---|---|---|---|")
    else:
        print("| command | median s | min s | max s | CPU s | repeats |\n|---|---|---|---|---|---|")
    chosen = {name: cmd for name, cmd in COMMANDS.items() if not args.only or any(s in name for s in args.only)}
    times = {(name, label): [] for name in chosen for label, _ in trees}
    cpus = {(name, label): [] for name in chosen for label, _ in trees}
    # Round-robin: each repeat times every command (and tree) once, so that the floor, the runs and
    # both trees see the same load, and "above the floor" is a difference within one repeat.
    for _ in range(args.repeats):
        for name, cmd in chosen.items():
            for label, root in (trees[:1] if name.endswith("(floor)") else trees):
                times[name, label] += time_command(cmd, root=root, cpu=cpus[name, label])
    floor = next((n for n in chosen if n.startswith("import torch (floor)")), None)
    for name in chosen:
        t, tc = times[name, "this tree"], cpus[name, "this tree"]
        if args.baseline:
            b, bc = (times[name, "baseline"], cpus[name, "baseline"]) if times[name, "baseline"] else (t, tc)
            print(f"| `{name}` | {statistics.median(b):.2f} | {statistics.median(t):.2f} | {min(b):.2f}-{max(b):.2f} | "
                  f"{min(t):.2f}-{max(t):.2f} | {statistics.median(bc):.2f} | {statistics.median(tc):.2f} | {len(t)} |",
                  flush=True)
        else:
            print(f"| `{name}` | {statistics.median(t):.2f} | {min(t):.2f} | {max(t):.2f} | {statistics.median(tc):.2f} | "
                  f"{len(t)} |", flush=True)
    if floor is not None:
        f = times[floor, "this tree"]
        for name in chosen:
            for label, _ in ([] if name.endswith("(floor)") else trees):
                above = [x - y for x, y in zip(times[name, label], f)]
                print(f"{label}: `{name}` is {statistics.median(above):.2f} s above `import torch` (median of the "
                      f"{len(above)} differences within a repeat; min {min(above):.2f}, max {max(above):.2f})")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
