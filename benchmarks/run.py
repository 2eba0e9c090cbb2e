"""The benchmark suite: ``python -m benchmarks.run`` (``--quick`` for a smoke run of a few seconds).

Prints one markdown table per benchmark and writes them, with the machine, to
``benchmarks/results.md`` (``--out``). Every figure is the median of ``--repeats`` runs (fewer for
the slowest baselines, as each table says) measured in this process, each compared with its
baseline in the same run. The README section "Performance and scale" explains the numbers.

1. ``experiment``: the paper experiment (30 runs x {assistive, agnostic} x 300 steps, default
   pool) as one batched program (:func:`torch_aitl.experiment.run_batched`) vs the same
   experiment one run at a time; plus the per-step operation count from ``torch.profiler``.
2. ``scale``: soft VI + feature expectations on the car world at ~10^3 .. 10^6 states, dense vs
   sparse, with the bytes a solve moves against the measured memory bandwidth.
3. ``pool``: candidates of objective (6) scored per second, pools of 10^2 .. 10^6.
4. ``imitation``: HumanCompatibleAI imitation's ``mce_partition_fh`` + ``mce_occupancy_measures``
   vs ``soft_value_iteration(..., horizon=H)`` + ``finite_horizon_occupancy`` on the same MDPs.
5. ``batched_vi``: soft VI over B = 1 .. 256 reward vectors at once, time per reward vector.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
BENCHMARKS = ("experiment", "scale", "pool", "imitation", "batched_vi")


@dataclass
class Table:
    """One benchmark's result: a markdown table with a title and notes."""

    title: str
    headers: list[str]
    rows: list[list[str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        out = [f"### {self.title}", "", "| " + " | ".join(self.headers) + " |", "|" + "---|" * len(self.headers)]
        out += ["| " + " | ".join(str(c) for c in r) + " |" for r in self.rows]
        if self.notes:
            out += [""] + [f"- {n}" for n in self.notes]
        return "\n".join(out) + "\n"


def timed(fn: Callable[[], object], repeats: int, warmup: int = 1) -> tuple[float, object]:
    """Median wall time of ``fn()`` over ``repeats`` calls (after ``warmup``), and its last result."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def fmt_bytes(n: float) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:,.1f} {unit}" if n < 100 * size else f"{n / size:,.0f} {unit}"
    return f"{n:.0f} B"


def fmt_s(t: float) -> str:
    if t >= 1:
        return f"{t:.2f} s"
    if t >= 1e-3:
        return f"{t * 1e3:.1f} ms"
    return f"{t * 1e6:.0f} µs"


def machine() -> dict[str, str]:
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        nproc = subprocess.run(["nproc"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        nproc = str(os.cpu_count())
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        mem = float("nan")
    return {
        "nproc": nproc, "cpu": model, "memory": f"{mem:.0f} GiB", "torch": torch.__version__,
        "torch threads": str(torch.get_num_threads()), "python": platform.python_version(),
        "load average (1 min) at start": f"{os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else "n/a",
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
    }


def memory_bandwidth(nbytes: int, repeats: int) -> float:
    """Copy bandwidth in bytes/s: ``dst.copy_(src)`` moves ``2 * nbytes`` (read + write)."""
    src = torch.ones(nbytes // 8, dtype=torch.float64)
    dst = torch.empty_like(src)
    t, _ = timed(lambda: dst.copy_(src), repeats, warmup=2)
    return 2 * nbytes / t


# ------------------------------------------------------------------------ 1. experiment


def _paper_configs(steps: int, runs: int):
    from torch_aitl.app.config import compose

    return [compose([f"teacher={t}", f"steps={steps}", f"runs={runs}"]) for t in ("assistive", "agnostic")]


def bench_experiment(quick: bool, repeats: int) -> Table:
    from torch.profiler import profile

    from torch_aitl.experiment import build_experiment, build_experiments, run_batched

    steps, runs = (3, 2) if quick else (300, 30)
    cfgs = _paper_configs(steps, runs)
    build_experiment(cfgs[0])  # one-time imports (torch.optim loads torch._dynamo) out of the timings

    def batched():
        return run_batched(build_experiments(cfgs))

    def per_teacher():
        return [build_experiment(c).run() for c in cfgs]

    def one_at_a_time():
        return [[build_experiment(c, run_ids=[r]).run() for r in range(runs)] for c in cfgs]

    t_batched, hist = timed(batched, repeats)
    t_build, _ = timed(lambda: build_experiments(cfgs), repeats)
    t_teacher, _ = timed(per_teacher, repeats)
    import dataclasses

    import torch_aitl.learners as learners_mod  # the same program with the two-step refresh (no fused pass)

    plan = learners_mod.solver_plan
    learners_mod.solver_plan = lambda *a, **kw: dataclasses.replace(plan(*a, **kw), fused=False)
    try:
        t_unfused, _ = timed(batched, repeats)
    finally:
        learners_mod.solver_plan = plan
    base_repeats = 1 if quick else max(1, min(3, repeats))
    t_single, single = timed(one_at_a_time, base_repeats, warmup=0)
    worst = 0.0
    for h, per_run in zip(hist, single):
        A = h.stacked()
        for r, hr in enumerate(per_run):
            B = hr.stacked()
            worst = max(worst, max(float((A[k][:, r].double() - B[k][:, 0].double()).abs().max()) for k in A))
    # Where the time goes: operations per step (the cost at this size is per-op overhead).
    exps = [build_experiment(c) for c in cfgs]
    n_prof = min(steps, 20)
    with profile() as prof:
        for _ in range(n_prof):
            for e in exps:
                e.step()
    ops = sum(e.count for e in prof.key_averages()) / n_prof
    total = 2 * runs * steps
    tab = Table(
        f"1. Paper experiment: {runs} runs x {{assistive, agnostic}} x {steps} steps (build included)",
        ["program", "wall time (median)", "repeats", "per step (both teachers)", "speed-up vs one run at a time"],
    )
    tab.rows.append(["one batched program (`build_experiments` + `run_batched`: one fused (2R, S) soft VI + evaluation pass per step)", fmt_s(t_batched),
                     repeats, fmt_s(t_batched / steps), f"**{t_single / t_batched:.1f}x**"])
    tab.rows.append(["the same, refresh in two steps (`soft_value_iteration` then `solve_forward`, no fused pass)",
                     fmt_s(t_unfused), repeats, fmt_s(t_unfused / steps), f"{t_single / t_unfused:.1f}x"])
    tab.rows.append(["batched per teacher (two `Experiment.run`, R runs each)", fmt_s(t_teacher), repeats,
                     fmt_s(t_teacher / steps), f"{t_single / t_teacher:.1f}x"])
    tab.rows.append([f"one run at a time ({2 * runs} x `build_experiment(cfg, run_ids=[r]).run()`)", fmt_s(t_single),
                     base_repeats, fmt_s(t_single / steps), "1.0x"])
    tab.notes += [
        f"{total} (run, step) updates; batched: {total / t_batched:,.0f} per second. Of the batched program's time, "
        f"{fmt_s(t_build)} (median) is the set-up (`build_experiments`: world, target and initial fit built once "
        f"for both teachers); one run at a time builds each run's own.",
        f"Largest difference between the batched and the one-at-a-time metrics (every metric, run and step): {worst:.1e}.",
        f"torch.profiler: {ops:.0f} aten operations per step of the two teachers (batched per teacher), "
        f"i.e. {fmt_s(t_teacher / steps / max(ops, 1))} of wall time per operation: per-op overhead, not FLOPs.",
    ]
    return tab


# ------------------------------------------------------------------------------ 2. scale


def _bytes_per_sweep(S: int, A: int, K: int, d: int, dense: bool) -> tuple[int, int]:
    """Model of the bytes one sweep over all states must move: (soft VI, feature expectations)."""
    if dense:
        return 8 * S * A * S + 16 * S, 8 * S * A * S + 16 * S * d
    prob = 8 if K > 1 else 0
    vi = S * A * K * (8 + 8 + prob) + 8 * S + 8 * S  # successor index + gathered V (+ prob); reward; V
    mu = S * A * K * (8 + 8 * d + prob) + 8 * S * A + 16 * S * d  # index + gathered rows; policy; X and rhs
    return vi, mu


def bench_scale(quick: bool, repeats: int, bandwidth: float, bw_bytes: int) -> Table:
    from torch_aitl import feature_expectations, soft_value_iteration
    from torch_aitl.envs import make_car_world
    from torch_aitl.layers import layered, soft_evaluate

    sizes = (1, 6) if quick else (6, 62, 625, 6250)
    dense_max = 10_000
    tab = Table(
        "2. Soft VI + feature expectations on the car world (one reward, float64)",
        ["S", "form", "soft VI", "feature exp.", "full solve", "sweeps (VI + mu)", "model bytes", "achieved",
         "of bandwidth", "fused pass", "repeats"],
    )
    agree, agree_fused = [], []
    for lpt in sizes:
        results = {}
        for sparse in (True, False):
            S = 8 * lpt * 20 + 1
            if not sparse and S > dense_max:
                tab.rows.append([f"{S:,}", "dense", "—", "—", "—", "—", f"T alone: {fmt_bytes(24 * S * S)}", "—",
                                 "—", "—", "—"])
                continue
            world = make_car_world(lanes_per_task=lpt, sparse=sparse)
            mdp = world.mdp
            r = world.reward(10 * world.true_weights)
            mdp.depth, layered(mdp)  # structure analysis, once per MDP: not part of a solve
            reps = repeats if S < 500_000 and (sparse or S < 5000) else max(1, min(3, repeats))
            t_vi, res = timed(lambda: soft_value_iteration(mdp, r), reps)
            t_mu, mu = timed(lambda: feature_expectations(mdp, res.policy), reps)
            K = 1 if not sparse else mdp.next_states.shape[-1]
            bvi, bmu = _bytes_per_sweep(S, 3, K, 10, not sparse)
            D = mdp.depth
            # Layered (sparse): each state once, plus the final backup for Q and the policy.
            # Dense: D exact full sweeps, plus that backup for VI.
            n_vi, n_mu = (2, 1) if sparse else (D + 1, D)
            moved = n_vi * bvi + n_mu * bmu
            achieved = moved / (t_vi + t_mu)
            fused = "—"
            if sparse:  # the same policy and mu in one pass (torch_aitl.layers.soft_evaluate); check it agrees
                t_fused, (pi_f, mu_f) = timed(lambda: soft_evaluate(mdp, r, mdp.features_masked), reps)
                agree_fused.append(max(float((pi_f - res.policy).abs().max()), float((mu_f - mu).abs().max())))
                fused = fmt_s(t_fused)
            tab.rows.append([f"{S:,}", f"sparse (K={K})" if sparse else "dense", fmt_s(t_vi), fmt_s(t_mu),
                             f"**{fmt_s(t_vi + t_mu)}**" if S > 900_000 else fmt_s(t_vi + t_mu), f"{n_vi} + {n_mu}",
                             fmt_bytes(moved), f"{achieved / 1e9:.2f} GB/s", f"{achieved / bandwidth:.0%}", fused, reps])
            results[sparse] = (res.V, mu)
        if len(results) == 2:
            agree.append(max(float((results[True][0] - results[False][0]).abs().max()),
                             float((results[True][1] - results[False][1]).abs().max())))
    tab.notes += [
        f"Measured copy bandwidth (`dst.copy_(src)` of {bw_bytes / 2**20:.0f} MiB, read + write, "
        f"{torch.get_num_threads()} thread(s)): {bandwidth / 1e9:.2f} GB/s.",
        "Model bytes: what the sweeps must move at least: per sweep over all S states, sparse soft VI reads the "
        "successor index and the gathered values (16 B per (s, a)) and reads/writes 16 B per state; feature "
        "expectations gather d = 10 numbers per (s, a) plus the index (88 B), read the policy (24 B per state) "
        "and read/write X (160 B per state). Dense: the (S, A, S) tensor (24 S^2 B) per sweep.",
        "Sweeps: the car world has depth D = 10, so the solvers are exact after D backups. Dense runs D full "
        "sweeps (matrix products); sparse updates each state once, in order of depth (one sweep's work), plus "
        "one full backup for Q and the policy. The structure analysis (depth, layers) runs once per MDP and is "
        "not timed.",
        "Dense vs sparse agree to " + (f"{max(agree):.1e}" if agree else "n/a") + " (max |dV|, |dmu|).",
        "Fused pass: `fused.soft_evaluate(mdp, r, phi)`, the policy and mu of the two columns before it in one "
        "layered pass (what the learner's refresh uses); it agrees with them to "
        + (f"{max(agree_fused):.1e}" if agree_fused else "n/a") + " (max |dpi|, |dmu|).",
    ]
    return tab


# ------------------------------------------------------------------------------- 3. pool


def bench_pool(quick: bool, repeats: int) -> Table:
    from torch_aitl.teachers import score_pool

    sizes = (100, 1000) if quick else (100, 1000, 10_000, 100_000, 1_000_000)
    g = torch.Generator().manual_seed(0)
    tab = Table("3. Pool scoring, objective (6): score every candidate and take the argmin (one run, d = 10)",
                ["pool size", "time per choice", "candidates / s", "repeats"])
    K, d = 8, 10
    for n in sizes:
        M = n // K
        mu_pi = torch.rand(1, K, d, generator=g, dtype=torch.float64)
        pool = torch.rand(1, K, M, d, generator=g, dtype=torch.float64)
        gap = torch.randn(1, d, generator=g, dtype=torch.float64)
        t, _ = timed(lambda: score_pool(mu_pi, pool, gap, 0.5).flatten(1).argmin(-1), repeats * (3 if n < 1e5 else 1))
        tab.rows.append([f"{K * M:,}", fmt_s(t), f"{K * M / t:,.3g}", repeats * (3 if n < 1e5 else 1)])
    tab.notes.append(f"{K} start states x M demonstrations each; `teachers.score_pool` as the assistive teacher "
                     "calls it, plus the argmin.")
    return tab


# -------------------------------------------------------------------------- 4. imitation


def _numpy_reference(T, reward, initial, gamma, H):
    """A from-the-maths numpy version of the finite-horizon recursions (used only when imitation is
    not installed; labelled as such): ``Q_t = r + gamma T V_{t+1}``, ``V_t = logsumexp_a Q_t``,
    ``D_{t+1} = sum_a (D_t pi_t[:, a]) T[:, a, :]``."""
    S, A, _ = T.shape
    V = np.zeros((H + 1, S))
    Q = np.zeros((H, S, A))
    for t in reversed(range(H)):
        Q[t] = reward[:, None] + gamma * (T @ V[t + 1])
        m = Q[t].max(1)
        V[t] = m + np.log(np.exp(Q[t] - m[:, None]).sum(1))
    pi = np.exp(Q - V[:H, :, None])
    D = np.zeros((H + 1, S))
    D[0] = initial
    for t in range(H):
        D[t + 1] = np.einsum("s,sa,sat->t", D[t], pi[t], T)
    return V[:H], pi, D, (gamma ** np.arange(H + 1))[:, None].__mul__(D).sum(0)


def _imitation_python(explicit: str | None) -> str | None:
    """An interpreter that can import imitation: this one, ``--imitation-python``, or the
    default venv of benchmarks/setup_imitation.sh."""
    for cand in (explicit, os.environ.get("AITL_IMITATION_PYTHON"), os.path.join(HERE, ".venv-imitation", "bin", "python")):
        if cand and os.path.exists(cand):
            return cand
    return None


def bench_imitation(quick: bool, repeats: int, imitation_python: str | None) -> Table:
    from torch_aitl import TabularMDP, soft_value_iteration
    from torch_aitl.envs import make_car_world
    from torch_aitl.evaluation import finite_horizon_occupancy

    in_process = importlib.util.find_spec("imitation") is not None
    py = None if in_process else _imitation_python(imitation_python)
    if in_process:
        py = sys.executable
    label = "imitation (numpy)" if py else "numpy reference (imitation not installed)"
    version = None
    sizes = (1,) if quick else (1, 6, 15)
    tab = Table(
        "4. Finite-horizon soft VI + occupancy measures vs HumanCompatibleAI imitation (same MDP, H and gamma)",
        ["S", "H", label, "torch-aitl dense", "torch-aitl sparse", "speed-up (sparse)", "max |dV|, |dpi|, |dD|, |dDcum|"],
    )
    for lpt in sizes:
        world = make_car_world(lanes_per_task=lpt)
        base = world.mdp
        H, gamma = world.horizon + 1, base.gamma
        # imitation has no terminal states: the absorbing state is an ordinary state with reward 0.
        sparse = TabularMDP(None, base.features, gamma, base.initial, next_states=base.next_states, next_probs=base.next_probs)
        dense = TabularMDP(base.dense_transitions(), base.features, gamma, base.initial)
        r = world.reward(10 * world.true_weights)
        S = sparse.num_states
        disc = gamma ** torch.arange(H + 1, dtype=torch.float64)

        def ours(mdp):
            res = soft_value_iteration(mdp, r, horizon=H)
            D = finite_horizon_occupancy(mdp, res.policy, mdp.initial)
            return res.V, res.policy, D, (disc[:, None] * D).sum(0)

        reps = repeats if S < 2000 else max(1, min(3, repeats))
        t_dense, _ = timed(lambda: ours(dense), reps)
        t_sparse, mine = timed(lambda: ours(sparse), reps)
        T = dense.transitions.numpy()
        if py:
            with tempfile.TemporaryDirectory() as tmp:
                src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
                np.savez(src, transitions=T, reward=r.numpy(), initial=base.initial.numpy(), gamma=gamma, horizon=H,
                         repeats=reps + 1)
                out = subprocess.run([py, os.path.join(HERE, "imitation_worker.py"), src, dst], capture_output=True,
                                     text=True, timeout=3600)
                if out.returncode != 0:
                    raise RuntimeError(f"imitation worker failed:\n{out.stderr[-3000:]}")
                f = np.load(dst)
                theirs = (f["V"], f["pi"], f["D"], f["Dcum"])
                t_them = float(np.median(f["seconds"][1:]))  # the first call warms up
                version = f"{f['version']} (numpy {f['numpy']}, {f['blas']})"
        else:
            t_them, theirs = timed(lambda: _numpy_reference(T, r.numpy(), base.initial.numpy(), gamma, H), reps)
        diffs = [float(np.abs(m.numpy() - t).max()) for m, t in zip(mine, theirs)]
        tab.rows.append([f"{S:,}", H, fmt_s(t_them), fmt_s(t_dense), fmt_s(t_sparse), f"{t_them / t_sparse:.1f}x",
                         ", ".join(f"{x:.0e}" for x in diffs)])
    tab.notes += [
        "One call = planning + occupancy: imitation's `mce_partition_fh(env, reward=r, discount=gamma)` then "
        "`mce_occupancy_measures(env, pi=pi, discount=gamma)` (dense numpy, (S, A, S) transitions); torch-aitl's "
        "`soft_value_iteration(mdp, r, horizon=H)` then `finite_horizon_occupancy(mdp, policy, P0)`.",
        "The MDP: the car world (lanes_per_task 1, 6, 15) with its absorbing state left unflagged (imitation has no "
        "terminal states), H = rows + 1 = 11 so every trajectory is absorbed, gamma = 0.99, reward <10 w, phi>. "
        "Dcum = sum_{t=0}^{H} gamma^t D_t in both.",
        (f"imitation {version} from {'this interpreter' if in_process else py}." if version or in_process else
         "imitation was not installed: the baseline column is a numpy implementation of the same recursions "
         "written from the maths (Ziebart 2010, eq. 9.1-9.3), not imitation's code. Install it with "
         "benchmarks/setup_imitation.sh."),
    ]
    return tab


# ------------------------------------------------------------------------- 5. batched VI


def bench_batched_vi(quick: bool, repeats: int) -> Table:
    from torch_aitl import soft_value_iteration
    from torch_aitl.envs import make_car_world

    sizes = (1,) if quick else (1, 62)
    Bs = (1, 4) if quick else (1, 4, 16, 64, 256)
    tab = Table("5. Batched soft VI over B reward vectors (car world, float64)",
                ["S", "B", "time per call", "time per reward vector", "vs B = 1", "repeats"])
    g = torch.Generator().manual_seed(0)
    for lpt in sizes:
        world = make_car_world(lanes_per_task=lpt)
        mdp = world.mdp
        base = None
        for B in Bs:
            r = world.reward(torch.randn(B, 10, generator=g, dtype=torch.float64))
            reps = repeats * 4 if mdp.num_states < 1000 else repeats
            t, _ = timed(lambda: soft_value_iteration(mdp, r), reps)
            base = t if base is None else base
            tab.rows.append([f"{mdp.num_states:,}", B, fmt_s(t), fmt_s(t / B), f"{base / (t / B):.1f}x", reps])
    tab.notes.append("`soft_value_iteration(mdp, r)` with r of shape (B, S): one call for all B rewards "
                     "(V, Q, policy and log-policy for each).")
    return tab


# --------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one repeat: a smoke test of a few seconds")
    parser.add_argument("--only", default=",".join(BENCHMARKS), help=f"comma-separated subset of {','.join(BENCHMARKS)}")
    parser.add_argument("--repeats", type=int, default=None, help="repeats per measurement (default 5; --quick 1)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default 1: the per-op-bound workloads are fastest single-threaded, "
                             "and OpenMP threads spin badly when other processes share the cores)")
    parser.add_argument("--out", default=os.path.join(HERE, "results.md"), help="markdown file to write")
    parser.add_argument("--imitation-python", default=None,
                        help="interpreter with imitation installed (default: $AITL_IMITATION_PYTHON or "
                             "benchmarks/.venv-imitation/bin/python)")
    args = parser.parse_args(argv)
    only = [b.strip() for b in args.only.split(",") if b.strip()]
    unknown = sorted(set(only) - set(BENCHMARKS))
    if unknown:
        parser.error(f"--only: unknown benchmarks {unknown}; expected some of {', '.join(BENCHMARKS)}")
    repeats = args.repeats or (1 if args.quick else 5)
    torch.set_num_threads(args.threads)
    torch.set_default_dtype(torch.float64)
    info = machine()
    header = ["# torch-aitl benchmarks", "", f"`python -m benchmarks.run{' --quick' if args.quick else ''}`"
              + (f" `--only {args.only}`" if args.only != ",".join(BENCHMARKS) else ""), "",
              "| machine | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in info.items()]
    print("\n".join(header), flush=True)
    sections = []
    t0 = time.perf_counter()
    for name in BENCHMARKS:
        if name not in only:
            continue
        if name == "experiment":
            tab = bench_experiment(args.quick, repeats)
        elif name == "scale":
            bw_bytes = (32 if args.quick else 256) * 2**20
            bandwidth = memory_bandwidth(bw_bytes, repeats + 2)
            tab = bench_scale(args.quick, repeats, bandwidth, bw_bytes)
        elif name == "pool":
            tab = bench_pool(args.quick, repeats)
        elif name == "imitation":
            tab = bench_imitation(args.quick, repeats, args.imitation_python)
        else:
            tab = bench_batched_vi(args.quick, repeats)
        sections.append(tab.markdown())
        print("\n" + sections[-1], flush=True)
    footer = (f"\nTotal benchmark time {time.perf_counter() - t0:.0f} s; load average (1 min) at the end "
              f"{os.getloadavg()[0]:.2f}.\n" if hasattr(os, "getloadavg") else "")
    print(footer)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(header) + "\n\n" + "\n".join(sections) + footer)
    return 0


if __name__ == "__main__":
    sys.exit(main())
