"""Solvers on MDPs with cycles: ``python -m benchmarks.solvers`` (``--quick``: a smoke run of seconds).

Gridworlds with cycles (:func:`torch_aitl.envs.gridworld.make_gridworld`: 5 actions, slip 0.2 so
K = 2 successors, 8 random binary features, no goal), n x n for n = 30, 100, 300, 1000, float64,
every figure the median of ``--repeats`` runs in this process, each against its baselines in the
same run. It writes its own section of ``benchmarks/results.md`` (``--out``), replacing the
previous one, or with ``--append`` adds its run at the end of that section (for a long run done
separately, e.g. ``--sizes 1000``).

Benchmarks (``--only``): 1 ``solve``, 2 ``batched``, 3 ``imitation``, 4 ``parts``.

1. ``solve``: soft VI + feature expectations ``mu (S, d)`` to 1e-10, at gamma 0.99 and 0.999:
   soft policy iteration with sweeps between its steps (``method="newton"``, the default) with
   each linear solver (``auto`` and each method) vs plain soft policy iteration
   (``method="pi"``, the previous default) vs today's plain soft VI + Neumann series (``method="vi"`` / ``"iterative"``) vs a vectorised numpy value
   iteration + Neumann series vs dense LU where it fits; the relative error against the most
   exact solve of the row group, the Bellman residual and mu's residual reached, and how many
   full passes over the MDP's arrays the time is worth at the measured memory bandwidth.
2. ``batched``: B = 1 .. 64 reward vectors in one call.
3. ``imitation``: HumanCompatibleAI imitation's finite-horizon ``mce_partition_fh`` +
   ``mce_occupancy_measures`` vs ``soft_value_iteration(..., horizon=H)`` +
   ``finite_horizon_occupancy`` at H = 100 (imitation needs the dense (S, A, S) array, so small n).
4. ``parts``: one backup (``soft_bellman_backup`` and soft policy iteration's state-major one),
   one LU factorisation, SuperLU's solve of 8 columns at once and one at a time, at n = 100; and
   soft VI + mu with and without the sweeps between Newton steps on small grids.

Baselines whose predicted time exceeds ``--budget`` seconds are skipped, with the prediction from
the measured cost of one sweep times the sweeps their tolerance needs (``log(tol) / log(gamma)``).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from benchmarks.run import HERE, Table, _imitation_python, fmt_bytes, fmt_s, machine, memory_bandwidth, timed

SECTION = "## Solvers on MDPs with cycles (`python -m benchmarks.solvers`)"
TOL = 1e-12  # Bellman / series step tolerance of every iterative method: errors ~1e-10 at gamma 0.99


def _world(n: int, gamma: float):
    from torch_aitl.envs.gridworld import make_gridworld

    return make_gridworld(n, gamma=gamma, seed=0).mdp


def _reward(mdp, B: int | None = None, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lam = torch.randn(*(() if B is None else (B,)), mdp.num_features, generator=g, dtype=mdp.dtype)
    return lam @ mdp.features_masked.T


def _sweep_bytes(mdp) -> int:
    """Bytes one Bellman backup must read at least: successor indices and probabilities, and V."""
    S, A, K = mdp.next_states.shape
    return S * A * K * (8 + 8) + 2 * S * 8


def _residuals(mdp, V, policy, mu) -> tuple[float, float]:
    """Relative Bellman residual ``max |B(V) - V| / max |V|`` and mu's ``max |phi + gamma P mu - mu| / max |mu|``."""
    from torch_aitl.planning import _state_action_reward, soft_bellman_backup

    r = _reward(mdp)
    _, BV = soft_bellman_backup(mdp, _state_action_reward(mdp, r, False), V)
    res_v = float((BV - V).abs().max() / V.abs().max().clamp_min(1.0))
    nxt = mdp.expect_next(mu.T)  # (d, S, A)
    back = mdp.features_masked + mdp.gamma * ((nxt * policy).sum(-1).T * mdp.nonterminal[:, None])
    res_mu = float((back - mu).abs().max() / mu.abs().max())
    return res_v, res_mu


def _numpy_vi_neumann(next_states, next_probs, reward, phi, gamma, tol):
    """Vectorised numpy soft VI then the Neumann series for mu (the baseline a user would write)."""
    V = np.zeros(reward.shape[0])
    P = next_probs
    it = 0
    while True:
        it += 1
        Q = reward[:, None] + gamma * (V[next_states] * P).sum(-1)
        m = Q.max(-1)
        V_new = m + np.log(np.exp(Q - m[:, None]).sum(-1))
        step = np.abs(V_new - V).max()
        V = V_new
        if step <= tol * max(1.0, np.abs(V).max()):
            break
    pi = np.exp(Q - V[:, None])
    W = pi[..., None] * P  # (S, A, K)
    mu = phi.copy()
    while True:
        new = phi + gamma * (mu[next_states] * W[..., None]).sum((1, 2))
        step = np.abs(new - mu).max()
        mu = new
        if step <= tol * max(1.0, np.abs(mu).max()):
            break
    return V, pi, mu, it


def _time_once(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def bench_solve(sizes, gammas, repeats: int, budget: float, bandwidth: float, max_gmres: int = 10**5,
                max_pi: int = 10**5) -> Table:
    from torch_aitl import ConvergenceError, linsolve
    from torch_aitl.evaluation import choose_method, feature_expectations
    from torch_aitl.planning import _state_action_reward, soft_bellman_backup, soft_value_iteration

    tab = Table(
        "1. Soft VI + feature expectations (d = 8) to 1e-10 on gridworlds with cycles, float64",
        ["n x n (S)", "gamma", "method", "time", "Newton steps / LU factorisations / backups", "rel. error (V, mu)",
         "residual (Bellman, mu)", "passes at bandwidth", "repeats"],
    )
    for n in sizes:
        for gamma in gammas:
            mdp = _world(n, gamma)
            S = mdp.num_states
            r = _reward(mdp)
            sweep = _sweep_bytes(mdp)
            r_sa = _state_action_reward(mdp, r, False)
            t_sweep, _ = timed(lambda: soft_bellman_backup(mdp, r_sa, torch.zeros(S, dtype=mdp.dtype)), 5)
            sweeps_needed = math.log(TOL) / math.log(gamma)
            auto = choose_method(mdp)
            methods = [("auto", "auto", "newton")]
            methods += [(m, m, "newton") for m in ("splu", "gmres") if m != auto and (m != "splu" or S <= 10**5)
                        and (m != "gmres" or S <= max_gmres)]
            if S <= 2500:
                methods.append(("dense", "dense", "newton"))
            if S <= max_pi:
                methods.append(("pi", auto, "pi"))
            results = {}
            for label, lin, how in methods:
                def run(lin=lin, how=how):
                    mdp.__dict__.pop("_lu_cache", None)  # start with no factorisation kept (the order stays)
                    res = soft_value_iteration(mdp, r, linear_method=lin, method=how)
                    return res, feature_expectations(mdp, res.policy, method=lin)
                reps = repeats if S <= 10**5 else 1
                warm = 1 if S <= 10**5 else 0
                try:
                    if warm:
                        run()
                    before = dict(linsolve.counts)
                    t, (res, mu) = timed(run, reps, warmup=0)
                except ConvergenceError as err:  # plain soft policy iteration can run out of Newton steps
                    tab.notes.append(f"n = {n}, gamma = {gamma}: {label} ({how}, {lin}) raised ConvergenceError: {err}")
                    continue
                facs = (linsolve.counts["factorisations"] - before["factorisations"]) / reps
                facs = f"{facs:.0f}" if lin in ("splu", "auto") and (lin != "auto" or auto == "splu") else "-"
                results[label] = (t, res.V, res.policy, mu, f"{res.newton_steps} / {facs} / {res.iterations}", reps)
            ref_label = "dense" if "dense" in results else ("splu" if "splu" in results or auto == "splu" else "auto")
            ref_label = ref_label if ref_label in results else "auto"
            _, V_ref, _, mu_ref, _, _ = results[ref_label]
            # Baselines: today's code path and numpy, when their predicted time fits the budget.
            baselines = []
            predicted = 2 * sweeps_needed * t_sweep * (1 + mdp.num_features)  # VI + the d-column series
            if predicted <= budget:
                def today():
                    res = soft_value_iteration(mdp, r, method="vi", max_iter=10**6)
                    return res, feature_expectations(mdp, res.policy, method="iterative")
                t, (res, mu) = _time_once(today)
                baselines.append(("today: soft VI + Neumann", t, res.V, res.policy, mu, f"- / - / {res.iterations}", 1))
                ns, nprob = mdp.next_states.numpy(), mdp.next_probs.numpy()
                t, (V, pi, mu_np, it) = _time_once(lambda: _numpy_vi_neumann(ns, nprob, r.numpy(), mdp.features_masked.numpy(),
                                                                           gamma, TOL))
                baselines.append(("numpy: soft VI + Neumann", t, torch.from_numpy(V), torch.from_numpy(pi),
                                  torch.from_numpy(mu_np), f"- / - / {it}", 1))
            else:
                tab.notes.append(f"n = {n}, gamma = {gamma}: the VI + Neumann baselines were skipped, predicted "
                                 f"{fmt_s(predicted)} ({sweeps_needed:.0f} sweeps for VI and for mu's series at "
                                 f"{fmt_s(t_sweep)} a backup) > budget {fmt_s(budget)}.")
            rows = [(k,) + v for k, v in results.items()] + baselines
            for label, t, V, pol, mu, steps, reps in rows:
                err_v = float((V - V_ref).abs().max() / V_ref.abs().max())
                err_mu = float((mu - mu_ref).abs().max() / mu_ref.abs().max())
                res_v, res_mu = _residuals(mdp, V, pol, mu)
                name = (f"Newton + sweeps + {auto} (auto)" if label == "auto" else
                        f"Newton + sweeps + {label}" if label in ("splu", "gmres", "dense") else
                        f"plain Newton + {auto} (`method='pi'`, before)" if label == "pi" else label)
                if label == ref_label:
                    name += " [reference]"
                tab.rows.append([f"{n} x {n} ({S:,})", gamma, name, fmt_s(t), steps, f"{err_v:.0e}, {err_mu:.0e}",
                                 f"{res_v:.0e}, {res_mu:.0e}", f"{t * bandwidth / sweep:,.0f}", reps])
                print("| " + " | ".join(str(c) for c in tab.rows[-1]) + " |", file=sys.stderr, flush=True)
            tab.notes.append(f"n = {n}, gamma = {gamma}: one Bellman backup {fmt_s(t_sweep)} "
                             f"({fmt_bytes(sweep)} read at least: {sweep / t_sweep / bandwidth:.0%} of bandwidth).")
    tab.notes += [
        "Newton + sweeps = soft policy iteration with value-iteration sweeps between its steps while far "
        "from the fixed point (`soft_value_iteration(mdp, r, linear_method=...)`, the default "
        "`method='newton'`), plain Newton = a Newton step after every backup (`method='pi'`, the previous "
        "default); both start with 10 value-iteration sweeps, then `feature_expectations(mdp, policy, "
        "method=...)` with the same linear solver. 'Newton steps / LU factorisations / backups': its linear "
        "solves, the sparse LU factorisations of one call (soft VI and mu together; each call starts with no "
        "factorisation kept; '-' where no splu runs) and all Bellman backups.",
        "today = `soft_value_iteration(mdp, r, method='vi')` + `feature_expectations(..., method='iterative')`, "
        "the code path before soft policy iteration; numpy = the same two fixed-point iterations written in "
        "vectorised numpy. Both stop at a step below 1e-12 (relative).",
        "rel. error: max |x - x_ref| / max |x_ref| against the row group's [reference] (dense LU where it fits, "
        "else splu). Residuals: Bellman max |B(V) - V| / max |V|; mu: max |phi + gamma P_pi mu - mu| / max |mu|.",
        "passes at bandwidth: time x measured copy bandwidth / bytes of one backup: how many full reads of the "
        "MDP's arrays the time would allow (the floor of an exact answer is tens).",
    ]
    return tab


def bench_batched(sizes, Bs, repeats: int, max_gmres: int = 1000) -> Table:
    from torch_aitl.evaluation import feature_expectations
    from torch_aitl.planning import soft_value_iteration

    tab = Table("2. Batched: B reward vectors in one call (soft VI + mu, gamma = 0.99)",
                ["n x n (S)", "B", "linear solver", "time per call", "per reward vector", "vs B = 1", "repeats"])
    for n in sizes:
        mdp = _world(n, 0.99)
        for lin in ("auto", "gmres") if mdp.num_states <= max_gmres else ("auto",):
            base = None
            for B in Bs:
                r = _reward(mdp, B)

                def run():
                    res = soft_value_iteration(mdp, r, linear_method=lin)
                    return feature_expectations(mdp, res.policy, method=lin)
                t, _ = timed(run, repeats)
                base = t if base is None else base
                tab.rows.append([f"{n} x {n} ({mdp.num_states:,})", B, lin, fmt_s(t), fmt_s(t / B),
                                 f"{base / (t / B):.1f}x", repeats])
                print("| " + " | ".join(str(c) for c in tab.rows[-1]) + " |", file=sys.stderr, flush=True)
    tab.notes.append("`soft_value_iteration(mdp, r)` with r (B, S), then `feature_expectations` (B, S, d); "
                     "splu factorises once per reward vector, GMRES runs all B x d columns as one batch.")
    return tab


def bench_imitation(sizes, horizon: int, repeats: int, imitation_python: str | None) -> Table:
    from torch_aitl import TabularMDP, soft_value_iteration
    from torch_aitl.evaluation import finite_horizon_occupancy

    py = _imitation_python(imitation_python)
    if py and subprocess.run([py, "-c", "import imitation.algorithms.mce_irl"], capture_output=True).returncode != 0:
        py = None  # present but not (yet) installed
    tab = Table(f"3. Finite horizon H = {horizon} vs HumanCompatibleAI imitation (same cyclic MDP, gamma = 0.99)",
                ["n x n (S)", "imitation" if py else "imitation (not installed)", "torch-aitl sparse", "speed-up",
                 "max |dV|, |dpi|, |dD|"])
    if py is None:
        tab.notes.append("imitation could not be found (run benchmarks/setup_imitation.sh, or pass "
                         "--imitation-python): its column is empty.")
    version = None
    for n in sizes:
        base = _world(n, 0.99)
        mdp = TabularMDP(None, base.features, 0.99, base.initial, next_states=base.next_states, next_probs=base.next_probs)
        r = _reward(mdp)

        def ours():
            res = soft_value_iteration(mdp, r, horizon=horizon)
            return res.V, res.policy, finite_horizon_occupancy(mdp, res.policy, mdp.initial)

        t_ours, mine = timed(ours, repeats)
        t_them, diffs = float("nan"), []
        if py:
            with tempfile.TemporaryDirectory() as tmp:
                src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
                np.savez(src, transitions=mdp.dense_transitions().numpy(), reward=r.numpy(), initial=mdp.initial.numpy(),
                         gamma=0.99, horizon=horizon, repeats=repeats + 1)
                out = subprocess.run([py, os.path.join(HERE, "imitation_worker.py"), src, dst], capture_output=True,
                                     text=True, timeout=3600)
                if out.returncode != 0:
                    raise RuntimeError(f"imitation worker failed:\n{out.stderr[-3000:]}")
                f = np.load(dst)
                t_them = float(np.median(f["seconds"][1:]))
                diffs = [float(np.abs(m.numpy() - t).max()) for m, t in zip(mine, (f["V"], f["pi"], f["D"]))]
                version = f"{f['version']} (numpy {f['numpy']}, {f['blas']})"
        tab.rows.append([f"{n} x {n} ({mdp.num_states:,})", fmt_s(t_them) if py else "—", fmt_s(t_ours),
                         f"{t_them / t_ours:.1f}x" if py else "—", ", ".join(f"{x:.0e}" for x in diffs) or "—"])
    tab.notes.append("imitation: `mce_partition_fh` + `mce_occupancy_measures` on the dense (S, A, S) array "
                     "(it has no sparse form, so the sizes stop where that array is ~1 GB); torch-aitl: "
                     "`soft_value_iteration(mdp, r, horizon=H)` + `finite_horizon_occupancy` on the sparse form."
                     + (f" imitation {version}." if version else ""))
    return tab


def bench_parts(repeats: int, quick: bool) -> Table:
    """What the soft policy iteration's choices rest on: a backup, a factorisation and a solve at
    n = 100, and sweeps between the Newton steps (``method="newton"``) against none (``"pi"``)
    on small grids (where ``SWEEP_MIN_STATES`` comes from)."""
    import scipy.sparse.linalg as spla

    import torch_aitl.planning as planning
    from torch_aitl import linsolve
    from torch_aitl.evaluation import feature_expectations
    from torch_aitl.planning import _Backups, _state_action_reward, soft_bellman_backup, soft_value_iteration

    tab = Table("4. Parts (gamma = 0.99, float64): backups, factorisation, solves; sweeps on small grids",
                ["what", "S", "time", "repeats"])
    n = 10 if quick else 100
    mdp = _world(n, 0.99)
    S = mdp.num_states
    r_sa = _state_action_reward(mdp, _reward(mdp), False)
    V = torch.zeros(S, dtype=mdp.dtype)
    reps = 20 * repeats
    t, _ = timed(lambda: soft_bellman_backup(mdp, r_sa, V), reps)
    tab.rows.append(["`soft_bellman_backup` (the `method='vi'` path)", f"{S:,}", fmt_s(t), reps])
    fast = _Backups(mdp, r_sa)
    Vs = fast.to_state_major(V)
    t, _ = timed(lambda: fast(Vs), reps)
    tab.rows.append(["state-major backup of soft policy iteration (scipy CSR product, CPU)", f"{S:,}", fmt_s(t), reps])
    fast.scipy = None
    t, _ = timed(lambda: fast(Vs), reps)
    tab.rows.append(["the same with torch's CSR product (the GPU path)", f"{S:,}", fmt_s(t), reps])
    pi = torch.softmax(torch.randn(1, S, mdp.num_actions, generator=torch.Generator().manual_seed(1),
                                   dtype=mdp.dtype), -1)
    vals = linsolve.policy_matrix_values(mdp, pi)
    linsolve.splu(mdp, vals, torch.ones(1, S, 1, dtype=mdp.dtype))  # finds the order
    asm = linsolve._assembly(mdp, linsolve.pattern(mdp))
    data = asm.data(vals[0].numpy(), mdp.gamma)
    t, lu = timed(lambda: linsolve._factor(mdp, spla, asm, data), repeats)
    tab.rows.append([f"one LU factorisation of I - gamma P_pi (fill {lu.lu.nnz:,})", f"{S:,}", fmt_s(t), repeats])
    b = np.asfortranarray(np.random.default_rng(0).standard_normal((S, mdp.num_features)))
    t, _ = timed(lambda: lu.lu.solve(b), reps)
    tab.rows.append([f"SuperLU solve of {mdp.num_features} columns at once", f"{S:,}", fmt_s(t), reps])
    t, _ = timed(lambda: lu._solve(b, "N"), reps)
    tab.rows.append([f"the same {mdp.num_features} columns one at a time (`splu`'s way)", f"{S:,}", fmt_s(t), reps])
    for side in ((3, 6) if quick else (6, 10, 12, 14, 16)):
        small = _world(side, 0.99)
        r = _reward(small)
        for how in ("newton", "pi"):
            keep = planning.SWEEP_MIN_STATES
            planning.SWEEP_MIN_STATES = 0  # sweeps at every size, to compare
            try:
                def run(how=how):
                    small.__dict__.pop("_lu_cache", None)
                    res = soft_value_iteration(small, r, method=how)
                    return res, feature_expectations(small, res.policy)
                t, (res, _) = timed(run, 10 * repeats)
            finally:
                planning.SWEEP_MIN_STATES = keep
            what = "with sweeps (`method='newton'`)" if how == "newton" else "no sweeps (`method='pi'`)"
            tab.rows.append([f"soft VI + mu, {side} x {side} grid, {what}: {res.newton_steps} Newton steps, "
                             f"{res.iterations} backups", f"{small.num_states:,}", fmt_s(t), 10 * repeats])
    tab.notes.append("Factorisation: `linsolve._factor` on a random softmax policy's matrix, in the MDP's kept order "
                     "(as every factorisation after the first). Small grids: the linear solver `auto` picks "
                     "(dense LU up to 256 states); `SWEEP_MIN_STATES` set to 0 for both rows.")
    return tab


def write_section(path: str, text: str, append: bool = False) -> None:
    """Replace this benchmark's section of ``path`` (from its heading to the next ``## ``) with
    ``text``, or with ``append`` add ``text`` at the end of the section (a further run)."""
    old = open(path).read() if os.path.exists(path) else ""
    if text.startswith(SECTION):  # a whole section, heading included
        text = text[len(SECTION):].lstrip("\n")
    start = old.find(SECTION)
    if start < 0:
        body = SECTION + "\n\n" + text
        new = old.rstrip() + "\n\n" + body if old else body
    else:
        end = old.find("\n## ", start + len(SECTION))
        kept = old[start:end if end >= 0 else len(old)].rstrip() + "\n\n" if append else SECTION + "\n\n"
        new = old[:start] + kept + text.rstrip() + ("\n" + old[end:] if end >= 0 else "\n")
    with open(path, "w") as f:
        f.write(new)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.solvers", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one repeat: a smoke test")
    parser.add_argument("--only", default="solve,batched,imitation,parts",
                        help="comma-separated subset of solve,batched,imitation,parts")
    parser.add_argument("--sizes", default=None, help="grid sides for benchmark 1 (default 30,100,300,1000)")
    parser.add_argument("--gammas", default=None, help="discounts for benchmark 1 (default 0.99,0.999; --quick 0.99)")
    parser.add_argument("--repeats", type=int, default=None, help="repeats per measurement (default 3; --quick 1)")
    parser.add_argument("--budget", type=float, default=None,
                        help="seconds a baseline may be predicted to take (default 120; --quick 60)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--max-gmres", type=int, default=10**5,
                        help="largest S with a GMRES row where GMRES is not the auto choice (it is slow on CPU)")
    parser.add_argument("--max-pi", type=int, default=10**5,
                        help="largest S with a plain soft policy iteration row (method='pi', the previous default)")
    parser.add_argument("--out", default=os.path.join(HERE, "results.md"), help="markdown file whose section to write")
    parser.add_argument("--append", action="store_true",
                        help="add this run at the end of the section instead of replacing the section")
    parser.add_argument("--imitation-python", default=None, help="interpreter with imitation installed")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_default_dtype(torch.float64)
    only = set(args.only.split(","))
    unknown = only - {"solve", "batched", "imitation", "parts"}
    if unknown:
        parser.error(f"--only: unknown benchmark(s) {sorted(unknown)}; expected solve, batched, imitation, parts")
    repeats = args.repeats or (1 if args.quick else 3)
    sizes = [int(x) for x in (args.sizes or ("6" if args.quick else "30,100,300,1000")).split(",")]
    gammas = [float(x) for x in (args.gammas or ("0.99" if args.quick else "0.99,0.999")).split(",")]
    bw_bytes = 2**24 if args.quick else 2**28
    bandwidth = memory_bandwidth(bw_bytes, 3 if args.quick else 5)
    info = machine()
    tables = []
    if "solve" in only:
        budget = args.budget if args.budget is not None else (60.0 if args.quick else 120.0)
        tables.append(bench_solve(sizes, gammas, repeats, budget, bandwidth, args.max_gmres,
                                  args.max_pi))
    if "batched" in only:
        tables.append(bench_batched([6] if args.quick else [30, 100], [1, 4] if args.quick else [1, 4, 16, 64], repeats))
        print(tables[-1].markdown(), file=sys.stderr, flush=True)
    if "imitation" in only:
        tables.append(bench_imitation([5] if args.quick else [10, 30], 100, repeats, args.imitation_python))
    if "parts" in only:
        tables.append(bench_parts(repeats, args.quick))
    command = "python -m benchmarks.solvers " + " ".join(argv if argv is not None else sys.argv[1:])
    head = [f"#### Run: `{command.strip()}`", "",
            "Machine: " + ", ".join(f"{k} {v}" for k, v in info.items())
            + f"; copy bandwidth {bandwidth / 1e9:.1f} GB/s (torch `copy_` of {fmt_bytes(bw_bytes)}).", ""]
    text = "\n".join(head) + "\n" + "\n".join(t.markdown() for t in tables)
    print(SECTION + "\n\n" + text)
    if args.out:
        write_section(args.out, text, append=args.append)
    return 0


if __name__ == "__main__":
    sys.exit(main())
