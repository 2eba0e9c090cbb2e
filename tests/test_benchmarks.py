"""Smoke test of the benchmark suite: ``python -m benchmarks.run --quick`` runs every benchmark at
tiny sizes and writes its markdown report (the real figures: benchmarks/results.md)."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_quick_benchmark_run_prints_and_writes_every_table(tmp_path):
    out = tmp_path / "results.md"
    # Keep the smoke test off a separately installed imitation: its own baseline (a numpy
    # reference of the same recursions) is enough to exercise the comparison code.
    env = dict(os.environ, AITL_IMITATION_PYTHON=str(tmp_path / "none"))
    proc = subprocess.run([sys.executable, "-m", "benchmarks.run", "--quick", "--out", str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    for title in ("### 1. Paper experiment", "### 2. Soft VI + feature expectations", "### 3. Pool scoring",
                  "### 4. Finite-horizon soft VI", "### 5. Batched soft VI"):
        assert title in text and title in proc.stdout
    for fact in ("| nproc |", "| cpu |", "| torch |"):
        assert fact in text
    # The comparisons agree: batched vs one run at a time, dense vs sparse, imitation (or its stand-in).
    exp = text.split("### 1.")[1].split("###")[0]
    worst = float(exp.split("step): ")[1].split(".\n")[0])
    assert worst < 1e-9
    cmp_row = [line for line in text.split("### 4.")[1].splitlines() if line.startswith("| 161 |")][0]
    assert all(float(x) < 1e-10 for x in cmp_row.split("|")[-2].split(","))


def test_unknown_benchmark_is_refused(tmp_path, capsys):
    sys.path.insert(0, ROOT)
    try:
        from benchmarks.run import main
    finally:
        sys.path.remove(ROOT)
    with pytest.raises(SystemExit) as err:
        main(["--quick", "--only", "nope", "--out", str(tmp_path / "r.md")])
    assert err.value.code == 2 and "unknown benchmarks" in capsys.readouterr().err
    assert not (tmp_path / "r.md").exists()


def test_quick_solver_benchmark_writes_its_section_once_and_agrees(tmp_path):
    out = tmp_path / "results.md"
    out.write_text("# Results\n\n## Other section\n\nkept\n")
    env = dict(os.environ, AITL_IMITATION_PYTHON=str(tmp_path / "none"))
    proc = subprocess.run([sys.executable, "-m", "benchmarks.solvers", "--quick", "--only", "solve,batched",
                           "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sys.path.insert(0, ROOT)
    try:
        from benchmarks.solvers import SECTION, write_section
    finally:
        sys.path.remove(ROOT)
    section = out.read_text().split(SECTION)[1].split("\n## ")[0]
    write_section(str(out), SECTION + section)  # a rerun replaces the section, keeps the rest
    text = out.read_text()
    assert text.count("## Solvers on MDPs with cycles") == 1 and "## Other section\n\nkept" in text
    assert "### 1. Soft VI + feature expectations" in text and "### 2. Batched" in text
    rows = [line for line in text.split("### 1.")[1].split("###")[0].splitlines() if line.startswith("| 6 x 6")]
    assert any("today" in r for r in rows) and any("numpy" in r for r in rows)
    for row in rows:  # every method within 1e-9 of the reference, V and mu
        errs = row.split("|")[6].split(",")
        assert all(float(e) < 1e-9 for e in errs), row


def test_pardiso_comparison_builds_the_policy_evaluation_matrix_and_names_its_extra(monkeypatch):
    import numpy as np

    from benchmarks.pardiso import gridworld_matrix, main

    A = gridworld_matrix(7, gamma=0.9)
    assert A.shape == (49, 49)
    np.testing.assert_allclose(A @ np.ones(49), 0.1 * np.ones(49), atol=1e-12)  # I - gamma P, P stochastic
    dense = A.toarray()
    off = dense - np.diag(np.diag(dense))
    assert (off <= 0).all() and (np.diag(dense) > np.abs(off).sum(axis=1)).all()  # an M-matrix
    monkeypatch.setitem(sys.modules, "pypardiso", None)  # not installed (it is not a dependency)
    with pytest.raises(SystemExit, match="needs pypardiso"):
        main(["7"])


def test_auto_threshold_benchmark_times_both_solvers_and_they_agree(capsys):
    from benchmarks.auto_thresholds import main

    rows = main(["--sides", "4,6", "--repeats", "1"])
    assert [r[0] for r in rows] == [16, 36] and all(r[1] > 0 and r[2] > 0 for r in rows)
    assert all(r[3] < 1e-9 for r in rows)  # the two solvers give the same mu
    assert "| 36 |" in capsys.readouterr().out


def test_teaching_benchmark_runs_cold_and_warm_and_they_agree():
    """``python -m benchmarks.teaching`` at a tiny size: both methods run (each in its own process),
    report their loop time and peak memory, and end at the same parameters."""
    sys.path.insert(0, ROOT)
    try:
        from benchmarks.teaching import main
    finally:
        sys.path.remove(ROOT)
    rows = main(["--sizes", "4", "--gammas", "0.9", "--steps", "3"])
    assert [r["method"] for r in rows] == ["cold", "warm"]
    assert all(r["loop"] > 0 and r["peak"] > 2**20 for r in rows)
    assert rows[0]["diff"] < 1e-8


def test_cli_benchmark_times_round_robin_and_reports_runs_above_the_floor(capsys, monkeypatch):
    """Each repeat times every command once, floor first; "above import torch" is the median of the
    differences within a repeat, not the difference of the medians."""
    sys.path.insert(0, ROOT)
    try:
        from benchmarks import cli
    finally:
        sys.path.remove(ROOT)
    order, clock = [], iter([1.0, 3.0, 10.0, 11.0, 2.0, 6.0])  # repeat 1: floor 1, run 3 (and so on)

    def timed(args, *, root, repeats=1, cpu=None):
        order.append(args[-1])
        cpu.append(0.5)
        return [next(clock)]

    monkeypatch.setattr(cli, "time_command", timed)
    cli.main(["--repeats", "3", "--only", "import torch (floor)", "logging.figures=false"])
    out = capsys.readouterr().out
    assert order == ["import torch", "logging.figures=false"] * 3
    # differences 2, 1, 4: median 2 (the medians' difference would be 6 - 2 = 4)
    assert "`train.py teacher=assistive logging.figures=false` is 2.00 s above `import torch` (median of the 3 " \
           "differences within a repeat; min 1.00, max 4.00)" in out
