"""Runs that cannot lose or fake results: the run-directory lock, collision-free default
directories, exit codes, verified resume against damaged logs, refused resume overrides, the
memory estimate and the summary's timings. Real ``train.py`` processes where processes matter
(locks, signals, sweeps, stray directories); the damage cases resume in-process (same code path).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import wait_for_checkpoint
from hydra import compose, initialize_config_dir

from torch_aitl.app import job, resources, runner
from torch_aitl.app.records import read_metrics, tensorboard_last_step
from torch_aitl.app.rundir import RunDirLocked, lock_run_dir
from torch_aitl.app.checkpoints import load_checkpoint, resume_conflicts
from torch_aitl.app.resources import check_memory
from torch_aitl.app.runner import run

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
FAST = ["runs=2", "logging.progress=false", "learner.init.method=gradient", "learner.init.iters=10"]
SMALL = ["steps=12", "teacher=agnostic", "logging.flush_every=4", "logging.figures=false", *FAST]


def _compose(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=overrides)


def _train(cwd, *args, **kw):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env=ENV, **kw)


def _popen(cwd, *args):
    return subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)


# ---------------------------------------------------------------------------- the lock


def test_a_locked_run_directory_is_refused_at_once_naming_the_holder(tmp_path):
    run_dir = tmp_path / "run"
    lock = lock_run_dir(str(run_dir))  # this test process holds it, as a first train.py would
    try:
        res = _train(tmp_path, f"hydra.run.dir={run_dir}", *SMALL)
        assert res.returncode == 3, res.stderr
        assert str(run_dir) in res.stderr and f"pid {os.getpid()}" in res.stderr
        assert "Traceback" not in res.stderr
        assert sorted(p.name for p in run_dir.iterdir()) == [".lock"]  # nothing of the second run
        with pytest.raises(RunDirLocked, match=str(os.getpid())):
            lock_run_dir(str(run_dir))
    finally:
        lock.release()
    lock_run_dir(str(run_dir)).release()  # released: the next run may take it


@pytest.mark.slow  # the lock's refusal: test_a_locked_run_directory_...; SIGTERM's exit: test_train.py
def test_two_train_processes_on_one_directory_and_an_interrupt(tmp_path):
    """The second run exits at once; the first is untouched, and SIGINT ends it with 130 after a
    checkpoint that matches its metrics.csv byte for byte."""
    import hashlib

    args = ["steps=5000", "teacher=assistive", "logging.flush_every=2", "logging.figures=false", *FAST]
    first_dir = tmp_path / "first"
    first = _popen(tmp_path, f"hydra.run.dir={first_dir}", *args)
    wait_for_checkpoint(first_dir / "checkpoint.pt", 4, first)
    second = _train(tmp_path, f"hydra.run.dir={first_dir}", *args)
    assert first.poll() is None, "the first run ended before the second started"
    assert second.returncode == 3 and f"pid {first.pid}" in second.stderr and str(first_dir) in second.stderr
    first.send_signal(signal.SIGINT)
    out, err = first.communicate(timeout=120)
    assert first.returncode == 128 + signal.SIGINT, err
    assert out.strip().splitlines()[-1].startswith(f"outputs: {first_dir}")
    log = load_checkpoint(str(first_dir / "checkpoint.pt"))["log"]
    data = (first_dir / "metrics.csv").read_bytes()
    assert len(data) == log["bytes"] and hashlib.sha256(data).hexdigest() == log["sha256"]
    assert (first_dir / ".hydra" / "config.yaml").exists() and not (first_dir / "summary.json").exists()


def test_the_default_run_directory_has_microseconds_and_the_pid():
    from hydra.core.utils import setup_globals

    from torch_aitl.app.rundir import register_resolvers

    setup_globals()  # Hydra's `now` resolver
    register_resolvers()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", return_hydra_config=True)
        resumed = compose("config", overrides=["resume=/some/run"], return_hydra_config=True)
    name = Path(cfg.hydra.run.dir).name  # HH-MM-SS-ffffff-<pid>
    assert name.endswith(f"-{os.getpid()}") and len(name.split("-")[3]) == 6
    assert resumed.hydra.run.dir == "/some/run"  # a resume writes into the run it continues
    assert Path(cfg.hydra.sweep.dir).name.endswith(f"-{os.getpid()}")


@pytest.mark.slow  # the directory names: test_the_default_run_directory_has_microseconds_and_the_pid
def test_default_run_directories_of_simultaneous_runs_differ(tmp_path):
    procs = [_popen(tmp_path, "steps=2", f"teacher={t}", "logging.figures=false", *FAST) for t in ("assistive", "agnostic")]
    outs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e for _, e in outs]
    dirs = [Path(o.strip().splitlines()[-1].removeprefix("outputs: ")) for o, _ in outs]
    assert dirs[0] != dirs[1] and all(d.parent.parent == tmp_path / "outputs" for d in dirs)
    for d, teacher in zip(dirs, ("assistive", "agnostic")):
        assert set(read_metrics(str(d / "metrics.csv"))) == {teacher}  # no interleaved rows
        assert json.loads((d / "summary.json").read_text())["finished"] is True


# ---------------------------------------------------------------------------- sweeps


def test_a_sweep_stops_at_its_first_failed_job(tmp_path):
    sweep = tmp_path / "sweep"
    res = _train(tmp_path, "-m", f"hydra.sweep.dir={sweep}", "learner.eta=-1,0.5", *SMALL)
    assert res.returncode == 2 and "learner.eta" in res.stderr
    assert not (sweep / "1").exists()


def test_an_interrupted_sweep_exits_with_the_signal_and_runs_no_further_job(tmp_path):
    # One job at a time (Hydra's basic launcher); the batched launcher's interruption: test_launcher.py.
    sweep = tmp_path / "sweep"
    proc = _popen(tmp_path, "-m", "hydra/launcher=basic", f"hydra.sweep.dir={sweep}", "teacher=agnostic,assistive",
                  "steps=150", "runs=4", "logging.flush_every=2", "logging.flush_seconds=0", "logging.figures=false",
                  *FAST[1:])
    wait_for_checkpoint(sweep / "0" / "checkpoint.pt", 2, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert not (sweep / "1").exists() and not (sweep / "0" / "summary.json").exists()
    assert f"Continue with: python train.py -m resume={sweep} " in out
    # Resumed as a sweep: job 0 continues from its checkpoint, job 1 (never started) runs anew.
    res = _train(tmp_path, "-m", f"resume={sweep}")
    assert res.returncode == 0, res.stderr
    summaries = [json.loads((sweep / str(j) / "summary.json").read_text()) for j in (0, 1)]
    assert [s["finished"] for s in summaries] == [True, True] and [s["processes"] for s in summaries] == [2, 1]
    assert [s["teacher"] for s in summaries] == ["agnostic", "assistive"] and not (tmp_path / "multirun").exists()
    assert read_metrics(str(sweep / "1" / "metrics.csv"))["assistive"]["step"].shape == (151, 4)


# ---------------------------------------------------------------------------- signals and disks


def test_an_interrupt_during_set_up_leaves_a_directory_the_same_command_reuses(tmp_path):
    run_dir = tmp_path / "run"
    slow_setup = ["learner.init.method=gradient", "learner.init.iters=500000", "runs=2", "logging.progress=false"]
    proc = _popen(tmp_path, f"hydra.run.dir={run_dir}", "steps=2", *slow_setup)
    deadline = time.time() + 120
    while not (run_dir / ".hydra").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)  # inside the initial fit
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "Traceback" not in err and err.strip().splitlines() == [err.strip()]
    assert f"during set-up, before the first checkpoint, in {run_dir}: nothing to resume" in err
    assert f"hydra.run.dir={run_dir} uses the directory again" in err
    assert sorted(p.name for p in run_dir.iterdir()) == [".lock"]
    res = _train(tmp_path, f"hydra.run.dir={run_dir}", "steps=2", *FAST, "logging.figures=false")
    assert res.returncode == 0, res.stderr


def test_signals_while_a_run_stops_never_print_a_traceback(tmp_path):
    """INT, INT, TERM in quick succession: the first stops the run after its step, the others are
    noted while it writes its checkpoint, figures and summary; the checkpoint matches the logs."""
    import hashlib

    run_dir = tmp_path / "run"
    proc = _popen(tmp_path, f"hydra.run.dir={run_dir}", "steps=5000", "logging.flush_every=1",
                  "logging.flush_seconds=0", *FAST)
    wait_for_checkpoint(run_dir / "checkpoint.pt", 3, proc)
    for sig in (signal.SIGINT, signal.SIGINT, signal.SIGTERM):
        proc.send_signal(sig)
        time.sleep(0.03)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode in (128 + signal.SIGINT, 128 + signal.SIGTERM), err
    assert "Traceback" not in err + out and "interrupted (SIGINT) at step" in out
    log = load_checkpoint(str(run_dir / "checkpoint.pt"))["log"]
    data = (run_dir / "metrics.csv").read_bytes()
    assert len(data) == log["bytes"] and hashlib.sha256(data).hexdigest() == log["sha256"]


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux) to fill the disk")
def test_a_full_disk_is_one_line_and_leaves_the_last_checkpoint_and_no_temporary_file(tmp_path, partial_and_full):
    cut, full = partial_and_full
    run_dir = tmp_path / "run"
    shutil.copytree(cut, run_dir)
    before = (run_dir / "checkpoint.pt").read_bytes()
    (run_dir / "checkpoint.pt.tmp").symlink_to("/dev/full")  # the next checkpoint's write: ENOSPC
    res = _train(tmp_path, f"resume={run_dir}")
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [res.stderr.strip()]
    assert res.stderr.startswith(f"error: cannot write {run_dir / 'checkpoint.pt'}: No space left on device; "
                                 f"the last checkpoint is intact: make room, then resume={run_dir}")
    assert not os.path.lexists(run_dir / "checkpoint.pt.tmp") and (run_dir / "checkpoint.pt").read_bytes() == before
    res = _train(tmp_path, f"resume={run_dir}")  # room again: the run finishes as if never stopped
    assert res.returncode == 0, res.stderr
    assert (run_dir / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()


def test_a_directory_that_cannot_be_made_is_one_line(tmp_path):
    (tmp_path / "afile").write_text("")
    for cmd in ([str(ROOT / "train.py"), "steps=2"], ["-m", "torch_aitl.app.fit", "env=car", "demos=D.npz"]):
        res = subprocess.run([sys.executable, *cmd, f"hydra.run.dir={tmp_path / 'afile' / 'run'}"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=300, env=ENV)
        assert res.returncode == 2 and res.stderr.strip().splitlines() == [res.stderr.strip()], res.stderr
        assert res.stderr.startswith(f"error: cannot use {tmp_path / 'afile' / 'run'}: Not a directory")


# ---------------------------------------------------------------------------- resume overrides


def test_resume_conflicts_name_each_key():
    saved = _compose(["teacher=assistive", "runs=30", "seed=0"])
    given = _compose(["teacher=agnostic", "runs=5", "seed=7", "steps=400", "logging.progress=false"])
    ovs = ["resume=/x", "teacher=agnostic", "runs=5", "seed=7", "steps=400", "logging.progress=false",
           "hydra.run.dir=/x", "+metrics.feature_gaps.grass=4"]
    found = resume_conflicts(saved, given, ovs)
    assert [c.split(" ")[0] for c in found] == ["teacher", "runs", "seed", "steps"]
    assert "saved 'assistive', given 'agnostic'" in found[0] and "cannot be extended" in found[3]


def test_resume_with_conflicting_overrides_is_refused_and_writes_nothing(tmp_path):
    run_dir, cwd = tmp_path / "run", tmp_path / "cwd"
    cwd.mkdir()
    assert _train(cwd, f"hydra.run.dir={run_dir}", *SMALL).returncode == 0
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"}
    res = _train(cwd, f"resume={run_dir}", "teacher=assistive", "runs=5", "seed=7")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    for key in ("teacher (saved 'agnostic', given 'assistive')", "runs (saved 2, given 5)", "seed (saved 0, given 7)"):
        assert key in res.stderr
    assert not (cwd / "outputs").exists()  # no stray run directory with a config that never ran
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"} == before


# ---------------------------------------------------------------------------- verified resume


def _interrupt_at(monkeypatch, step):
    """Make the next in-process run receive SIGTERM (from itself, synchronously) during ``step``."""
    build = runner.build_experiment

    def build_and_arm(*a, **kw):
        exp = build(*a, **kw)
        inner = exp._teach  # the batched loop calls it once per step, before the step is logged

        def armed_teach(*args, **kwargs):
            out = inner(*args, **kwargs)
            if exp.t == step:
                os.kill(os.getpid(), signal.SIGTERM)  # the runner's handler defers it to the end of the step
            return out

        exp._teach = armed_teach
        return exp

    monkeypatch.setattr(runner, "build_experiment", build_and_arm)


@pytest.fixture(scope="module")
def partial_and_full(tmp_path_factory):
    """An uninterrupted run and one interrupted at step 6 (checkpoint after the block of steps 5-6)."""
    base = tmp_path_factory.mktemp("runs")
    cfg = _compose(SMALL)
    run(cfg, str(base / "full"))
    mp = pytest.MonkeyPatch()
    _interrupt_at(mp, 6)
    try:
        out = run(cfg, str(base / "cut"))
    finally:
        mp.undo()
    assert out["interrupted"] and out["step"] == 6 and out["signal"] == "SIGTERM"
    return base / "cut", base / "full"


def _resume(run_dir, capsys):
    summary = run(_compose([f"resume={run_dir}"]), str(run_dir), overrides=[f"resume={run_dir}"])
    return summary, capsys.readouterr().out


def _damage_cases():
    def cut_mid_line(b):
        return b[: b.rindex(b"\n", 0, len(b) - 1) + 20]

    return {
        "deleted": (None, "is missing"),
        "cut mid-line": (cut_mid_line, "its last line cut mid-row"),
        "truncated at a row": (lambda b: b[: b.rindex(b"\n", 0, len(b) - 1) + 1], "is truncated"),
        "blank last line": (lambda b: b[: b.rindex(b"\n", 0, len(b) - 1) + 1] + b"\r\n", "is blank"),
        "a value changed": (lambda b: b.replace(b"agnostic,1,3,", b"agnostic,1,3,7", 1), "differs from the checkpoint"),
        "only the header": (lambda b: b[: b.index(b"\n") + 1], "is truncated"),
    }


@pytest.mark.parametrize("case", list(_damage_cases()))
def test_resume_restores_damaged_metrics_exactly_and_says_so(tmp_path, partial_and_full, capsys, case):
    cut, full = partial_and_full
    run_dir = tmp_path / "run"
    shutil.copytree(cut, run_dir)
    edit, message = _damage_cases()[case]
    path = run_dir / "metrics.csv"
    if edit is None:
        path.unlink()
    else:
        path.write_bytes(edit(path.read_bytes()))
    summary, out = _resume(run_dir, capsys)
    assert summary["finished"] and summary["processes"] == 2
    assert str(path) in out and message in out and "rewrote its 14 rows (steps 0-6)" in out
    assert path.read_bytes() == (full / "metrics.csv").read_bytes()


def test_rows_written_after_the_last_checkpoint_are_recomputed(tmp_path, partial_and_full, capsys):
    """A process killed between writing a block and its checkpoint leaves extra rows: they are cut back
    silently (nothing is lost: the resume computes them again, identically)."""
    cut, full = partial_and_full
    run_dir = tmp_path / "run"
    shutil.copytree(cut, run_dir)
    full_rows = (full / "metrics.csv").read_bytes()
    (run_dir / "metrics.csv").write_bytes(full_rows[: len((cut / "metrics.csv").read_bytes()) + 300])
    _, out = _resume(run_dir, capsys)
    assert "rewrote" not in out
    assert (run_dir / "metrics.csv").read_bytes() == full_rows


def test_resume_rewrites_lost_tensorboard_steps(tmp_path, partial_and_full, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cut, full = partial_and_full
    run_dir = tmp_path / "run"
    shutil.copytree(cut, run_dir)
    assert tensorboard_last_step(str(run_dir / "tb")) == 6
    shutil.rmtree(run_dir / "tb")
    _, out = _resume(run_dir, capsys)
    assert "has steps up to -1, the checkpoint 6; rewrote steps 0-6" in out
    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    ref = EventAccumulator(str(full / "tb"), size_guidance={"scalars": 0})
    ref.Reload()
    got = [(e.step, e.value) for e in acc.Scalars("metrics/lambda_dist")]
    assert got == [(e.step, e.value) for e in ref.Scalars("metrics/lambda_dist")] and len(got) == 13


def test_a_checkpoint_whose_rows_do_not_match_its_digest_is_refused(tmp_path, partial_and_full):
    import torch

    cut, _ = partial_and_full
    run_dir = tmp_path / "run"
    shutil.copytree(cut, run_dir)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    state["log"]["values"][2, 0, 0] += 1.0
    torch.save(state, run_dir / "checkpoint.pt")
    before = (run_dir / "metrics.csv").read_bytes()
    with pytest.raises(ValueError, match=r"checkpoint\.pt is damaged.*metrics\.csv"):
        run(_compose([f"resume={run_dir}"]), str(run_dir), overrides=[f"resume={run_dir}"])
    assert (run_dir / "metrics.csv").read_bytes() == before


def test_wall_and_loop_time_add_up_over_resumes_and_a_finished_run_is_left_alone(tmp_path, partial_and_full, capsys):
    cut, full = partial_and_full
    run_dir = tmp_path / "run"
    shutil.copytree(cut, run_dir)
    first = load_checkpoint(str(run_dir / "checkpoint.pt"))["timing"]
    summary, _ = _resume(run_dir, capsys)
    assert summary["processes"] == 2 and "wall_seconds" in summary["timing"] and "loop_seconds" in summary["timing"]
    assert summary["wall_seconds"] > first["wall_seconds"] and summary["loop_seconds"] > first["loop_seconds"]
    assert summary["wall_seconds"] >= summary["loop_seconds"] > 0
    assert json.loads((full / "summary.json").read_text())["processes"] == 1
    written = (run_dir / "summary.json").read_bytes()
    again, out = _resume(run_dir, capsys)
    assert "already finished" in out and again == summary
    assert (run_dir / "summary.json").read_bytes() == written


def test_a_run_directory_elsewhere_than_the_resumed_one_is_refused(tmp_path, partial_and_full):
    cut, _ = partial_and_full
    with pytest.raises(ValueError, match="writes into its own directory only"):
        run(_compose([f"resume={cut}"]), str(tmp_path / "other"), overrides=[f"resume={cut}"])


# ---------------------------------------------------------------------------- memory


def test_memory_estimate_refuses_naming_runs(monkeypatch):
    cfg = _compose(["runs=100000"])
    monkeypatch.setattr(resources, "available_memory", lambda: 2 << 30)
    with pytest.raises(ValueError, match=r"runs=100000 .*needs about [0-9.]+ GiB .*2\.0 GiB available"):
        check_memory(cfg)
    check_memory(_compose([]))  # the paper's size fits


@pytest.mark.slow  # the refusal itself: test_memory_estimate_refuses_naming_runs
def test_memory_estimate_bounds_the_measured_peak():
    """The estimate is an upper bound on the real peak (RSS) and not a wild one."""
    code = ("import resource, sys; from hydra import compose, initialize_config_dir; from torch_aitl.experiment import "
            "build_experiment; from torch_aitl.app.resources import estimate_memory\n"
            f"with initialize_config_dir(config_dir={str(ROOT / 'conf')!r}, version_base='1.3'):\n"
            "    cfg = compose('config', overrides=sys.argv[1:])\n"
            "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "exp = build_experiment(cfg); exp.run()\n"
            "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) * 1024, estimate_memory(cfg))")
    for teacher in ("agnostic", "assistive"):
        res = subprocess.run([sys.executable, "-c", code, f"teacher={teacher}", "runs=3000", "steps=20",
                              "learner.init.method=gradient", "learner.init.iters=2"],
                             capture_output=True, text=True, env=ENV, timeout=300, check=True)
        peak, estimate = map(int, res.stdout.split())
        print(teacher, "peak", peak, "estimate", estimate)
        assert peak < estimate < 20 * peak + (300 << 20), (teacher, peak, estimate)


def _grid_npz(path, n=12):
    import numpy as np

    from torch_aitl.envs.gridworld import make_gridworld
    from torch_aitl.mdp_io import save_mdp

    w = make_gridworld(n, gamma=0.99, seed=0)
    save_mdp(path, w.mdp)
    with np.load(path) as f:
        arrays = dict(f)
    np.savez(path, **arrays, true_weights=np.linspace(-1, 1, w.mdp.num_features))
    return path


def test_a_tabular_world_is_sized_once_built_and_refused_before_its_target(tmp_path, monkeypatch):
    from torch_aitl.experiment import build_world

    world_cfg = ["env=npz", f"env.path={_grid_npz(tmp_path / 'g.npz')}", "steps=3"]
    cfg = _compose(world_cfg)
    assert resources.estimate_memory(cfg) is None  # not from the config alone
    world = build_world(cfg)
    sizes = {t: resources.estimate_memory(_compose([*world_cfg, f"teacher={t}"]), world)
             for t in ("assistive", "agnostic", "curriculum")}
    assert sizes["agnostic"] < sizes["assistive"] < sizes["curriculum"]  # no pool < a pool < a pool and its codes
    more = resources.estimate_memory(_compose([*world_cfg, "runs=60"]), world)
    assert more - sizes["assistive"] >= 30 * 8 * 3 * world.mdp.num_states * (world.mdp.num_actions + 2 * 8)
    big = _compose([*world_cfg, "runs=100000"])
    monkeypatch.setattr(resources, "available_memory", lambda: 2 << 30)
    monkeypatch.setattr(runner, "build_experiment", lambda *a, **k: pytest.fail("built past the memory check"))
    with pytest.raises(ValueError, match=r"runs=100000 .*needs about [0-9.]+ GiB .*2\.0 GiB available"):
        run(big, str(tmp_path / "run"))


def test_a_finite_horizon_is_sized_and_a_long_one_refused_naming_the_horizon(tmp_path, monkeypatch):
    from torch_aitl.experiment import build_world

    world_cfg = ["env=npz", f"env.path={_grid_npz(tmp_path / 'g.npz')}", "steps=3", "learner.horizon=finite"]
    sizes = {}
    for H in (1000, 2000, 99999):
        cfg = _compose([*world_cfg, f"env.horizon={H}"])
        sizes[H] = resources.estimate_memory(cfg, build_world(cfg))
    world = build_world(_compose(world_cfg))
    S, A = world.mdp.num_states, world.mdp.num_actions
    assert sizes[2000] - sizes[1000] >= 30 * 1000 * S * (A + 2) * 8  # the (H, S, A) tables of every run
    infinite = _compose([*world_cfg[:-1], "env.horizon=99999"])
    assert resources.estimate_memory(infinite, build_world(infinite)) < sizes[1000]  # no time-indexed tables
    monkeypatch.setattr(resources, "available_memory", lambda: 2 << 30)
    monkeypatch.setattr(runner, "build_experiment", lambda *a, **k: pytest.fail("built past the memory check"))
    with pytest.raises(ValueError, match=r"^env.horizon=99999 with learner.horizon=finite .*needs about [0-9.]+ GiB "
                                         r".*available; lower env.horizon or runs, or learner.horizon=infinite$"):
        run(_compose([*world_cfg, "env.horizon=99999"]), str(tmp_path / "run"))


@pytest.mark.slow  # the refusal itself: test_a_tabular_world_is_sized_once_built_and_refused_before_its_target
def test_tabular_memory_estimate_bounds_the_measured_peak(tmp_path):
    """On a gridworld with cycles the estimate bounds the peak RSS of a whole train.py run, and not wildly."""
    path = _grid_npz(tmp_path / "g.npz", n=20)
    code = ("import sys; from hydra import compose, initialize_config_dir; from torch_aitl.experiment import "
            "build_world; from torch_aitl.app.resources import estimate_memory\n"
            f"with initialize_config_dir(config_dir={str(ROOT / 'conf')!r}, version_base='1.3'):\n"
            "    cfg = compose('config', overrides=sys.argv[1:])\n"
            "print(estimate_memory(cfg, build_world(cfg)))")
    for teacher in ("agnostic", "assistive"):
        args = ["env=npz", f"env.path={path}", f"teacher={teacher}", "steps=3"]
        estimate = int(subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=ENV,
                                      timeout=300, check=True).stdout)
        # The peak RSS of train.py's process, measured by a fresh parent (its only child).
        measure = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
                   "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
        res = subprocess.run([sys.executable, "-c", measure, sys.executable, str(ROOT / "train.py"), *args,
                              f"hydra.run.dir={tmp_path / teacher}", "logging.progress=false",
                              "logging.figures=false"], capture_output=True, text=True, env=ENV, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        peak = int(res.stdout) * 1024
        print(teacher, "peak", peak, "estimate", estimate)
        assert peak < estimate < 2 * peak, (teacher, peak, estimate)


def test_train_refuses_a_run_too_big_for_memory_before_computing(tmp_path):
    t0 = time.perf_counter()
    res = _train(tmp_path, f"hydra.run.dir={tmp_path / 'run'}", "runs=100000000", "logging.progress=false")
    assert res.returncode == 2 and "runs=100000000" in res.stderr and "GiB available" in res.stderr
    assert "Traceback" not in res.stderr and sorted(p.name for p in (tmp_path / "run").iterdir()) == [".lock"]
    assert time.perf_counter() - t0 < 120


# ---------------------------------------------------------------------------- blocks and logs


def _block_steps(monkeypatch, overrides, tmp_path):
    """The steps at which a run writes its blocks (and checkpoints), and its metrics.csv bytes."""
    steps = []
    write = job.Job.checkpoint

    def recording(self, **kw):
        steps.append(self.exp.t)
        return write(self, **kw)

    monkeypatch.setattr(job.Job, "checkpoint", recording)
    run(_compose([*SMALL, *overrides]), str(tmp_path))
    return steps, (tmp_path / "metrics.csv").read_bytes()


def test_blocks_follow_flush_every_and_flush_seconds_and_write_the_same_rows(tmp_path, monkeypatch):
    every, rows_every = _block_steps(monkeypatch, ["logging.flush_seconds=0"], tmp_path / "every")
    assert every == [0, 4, 8, 12]  # flush_every=4
    # A block at most every hour: the first step's, then the last (and a signal's, elsewhere).
    rare, rows_rare = _block_steps(monkeypatch, ["logging.flush_seconds=3600"], tmp_path / "rare")
    assert rare == [0, 12]
    assert rows_rare == rows_every
    load = load_checkpoint(str(tmp_path / "rare" / "checkpoint.pt"))
    assert load["step"] == 12 and load["log"]["bytes"] == len(rows_rare)


def test_flush_seconds_must_be_a_non_negative_number(tmp_path):
    res = _train(tmp_path, f"hydra.run.dir={tmp_path / 'run'}", "logging.flush_seconds=-1", *SMALL)
    assert res.returncode == 2 and "logging.flush_seconds=-1" in res.stderr and "Traceback" not in res.stderr


def _accumulated(path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(path), size_guidance={"scalars": 0, "histograms": 0})
    acc.Reload()
    return acc


def test_task_histograms_are_those_over_tensorboards_default_buckets(tmp_path):
    import numpy as np
    from torch.utils.tensorboard import SummaryWriter

    from torch_aitl.app.records import TensorBoardLog

    gen = np.random.default_rng(0)
    for k, tasks in enumerate((gen.integers(0, 8, (40, 30)), gen.integers(0, 300, (5, 7)), np.full((3, 4), 5),
                               np.array([[0, 0, 7], [2, 2, 2]]), np.array([[1, 1, 1]]))):
        steps = np.arange(1, len(tasks) + 1)
        ours = TensorBoardLog(str(tmp_path / f"ours{k}"))
        ours.write_block(["x"], steps, tasks, np.zeros((len(tasks), tasks.shape[1], 1)))
        ours.close()
        with SummaryWriter(str(tmp_path / f"theirs{k}")) as theirs:  # every edge of the default buckets
            for step, row in zip(steps.tolist(), tasks):
                theirs.add_histogram("curriculum/task", row.astype(float), step)
        got = [(e.step, e.histogram_value) for e in _accumulated(tmp_path / f"ours{k}").Histograms("curriculum/task")]
        want = [(e.step, e.histogram_value) for e in _accumulated(tmp_path / f"theirs{k}").Histograms("curriculum/task")]
        assert got == want and len(got) == len(tasks)


def test_a_resumed_tensorboard_log_replaces_the_steps_it_writes_again(tmp_path):
    import numpy as np

    from torch_aitl.app.records import TensorBoardLog

    tasks = np.zeros((6, 2), dtype=np.int64)
    first = TensorBoardLog(str(tmp_path))
    first.write_block(["x"], np.arange(6), tasks, np.ones((6, 2, 1)))
    first.close()
    again = TensorBoardLog(str(tmp_path), purge_step=3)  # a resume from the checkpoint of step 2
    again.write_block(["x"], np.arange(3, 5), tasks[:2], np.full((2, 2, 1), 2.0))
    again.close()
    scalars = [(e.step, e.value) for e in _accumulated(tmp_path).Scalars("metrics/x")]
    assert scalars == [(0, 1.0), (1, 1.0), (2, 1.0), (3, 2.0), (4, 2.0)]


def test_the_config_and_hparams_session_are_in_the_runs_own_directory(tmp_path):
    from tensorboard.plugins.hparams import plugin_data_pb2

    from torch_aitl.app.records import TensorBoardLog

    log = TensorBoardLog(str(tmp_path))
    log.add_config("a: 1\n", {"steps": 3, "teacher.name": "assistive", "none": None}, {"value_gap": 0.25})
    log.close()
    assert all(p.is_file() for p in tmp_path.iterdir())  # no run of its own in a subdirectory
    acc = _accumulated(tmp_path)
    assert [e.value for e in acc.Scalars("hparam/value_gap")] == [0.25]
    start = plugin_data_pb2.HParamsPluginData.FromString(
        acc.PluginTagToContent("hparams")["_hparams_/session_start_info"]).session_start_info
    assert dict(start.hparams)["steps"].number_value == 3 and "none" not in start.hparams
    assert b"a: 1" in acc.Tensors("config/text_summary")[0].tensor_proto.string_val[0]


def test_read_metrics_reads_plain_files_as_the_csv_reader_does(tmp_path, partial_and_full):
    import numpy as np

    from torch_aitl.app import records

    _, full = partial_and_full
    text = (full / "metrics.csv").read_bytes().decode()
    lines = text.split("\r\n")
    variants = {"as written": text, "LF endings": text.replace("\r\n", "\n"),
                "a repeated and a missing row": "\r\n".join(lines[:5] + lines[7:12] + lines[3:4]) + "\r\n",
                "two teachers": text + "\r\n".join(x.replace("agnostic", "other", 1) for x in lines[1:6]) + "\r\n",
                "quoted names": text.replace("agnostic", '"agno,stic"')}
    for name, data in variants.items():
        path = tmp_path / "m.csv"
        path.write_bytes(data.encode())
        fast = records.read_metrics(str(path))
        assert ('"' in data) == (records._read_plain(data) is None), name
        with open(path, newline="") as f:  # the reference: the csv module, row by row
            import csv

            rows = list(csv.reader(f))
        for teacher in {r[0] for r in rows[1:]}:
            sub = [r for r in rows[1:] if r[0] == teacher]
            steps, runs = sorted({int(r[2]) for r in sub}), sorted({int(r[1]) for r in sub})
            for r in sub:
                i, j = steps.index(int(r[2])), runs.index(int(r[1]))
                last = [x for x in sub if x[1] == r[1] and x[2] == r[2]][-1]
                for c, v in zip(rows[0][3:], last[3:]):
                    assert np.array_equal(fast[teacher][c][i, j], float(v), equal_nan=True), (name, c)
            assert fast[teacher]["lambda_dist"].shape == (len(steps), len(runs))
    for bad, message in (("\r\n".join(lines[:4] + [""] + lines[4:]), "line 5 has 0 fields"),
                         (text.replace(",0.", ",x.", 1), "is not numeric")):
        path = tmp_path / "bad.csv"
        path.write_bytes(bad.encode())
        with pytest.raises(ValueError, match=message):
            records.read_metrics(str(path))


def test_read_metrics_of_a_file_this_process_wrote_equals_parsing_it(tmp_path):
    # A sweep's report reads its jobs' metrics.csv from the rows in memory: the same tables as parsing
    # the file, value for value (each rounded as the file holds it); a file changed since is parsed.
    import numpy as np
    import torch

    from torch_aitl.app import records

    path = str(tmp_path / "metrics.csv")
    R = 5
    log = records.MetricsLog(path, "assistive", [3, 1, 4, 0, 2], ["a", "b", "c"])
    gen = torch.Generator().manual_seed(0)
    for t in range(40):
        row = {"task": torch.randint(-1, 8, (R,), generator=gen),
               "a": torch.randn(R, generator=gen, dtype=torch.float64).exp() * 1e-7,
               "b": torch.randn(R, generator=gen, dtype=torch.float64) * 1e9}
        if t % 3:
            row["c"] = torch.rand(R, generator=gen, dtype=torch.float64)  # NaN on the other steps
        log.add(t, row)
        if t % 7 == 0:
            log.write_pending()
    log.write_pending()
    log.close()
    mem = records.read_metrics(path)
    some = records.read_metrics(path, ["task", "b", "nope"])
    records._WRITTEN.clear()
    disk = records.read_metrics(path)
    assert isinstance(mem["assistive"], records._WrittenTable) and not isinstance(disk["assistive"], records._WrittenTable)
    assert list(mem) == list(disk) == ["assistive"] and list(mem["assistive"]) == list(disk["assistive"])
    assert list(some["assistive"]) == ["task", "b"]
    for c, want in disk["assistive"].items():
        got = np.asarray(mem["assistive"][c])
        assert got.dtype == want.dtype and np.array_equal(got, want, equal_nan=True), c
        assert not np.array_equal(got, log.tables()["assistive"][c], equal_nan=True) or c in ("run", "step", "task", "c")
    assert np.array_equal(some["assistive"]["b"], disk["assistive"]["b"])

    log = records.MetricsLog(path, "agnostic", [0, 1], ["a"])  # rewritten, then changed behind its back
    log.add(0, {"task": torch.tensor([1, 2]), "a": torch.tensor([0.5, 0.25], dtype=torch.float64)})
    log.write_pending()
    log.close()
    with open(path, "r+b") as f:
        data = f.read()
        f.seek(0)
        f.write(data.replace(b"0.25", b"0.75"))
    assert records.read_metrics(path)["agnostic"]["a"].tolist() == [[0.5, 0.75]]


# ---------------------------------------------------------------------------- the figures


def test_the_figures_start_with_the_last_checkpoint_and_hold_every_row(tmp_path, monkeypatch):
    """The drawer gets the figures before the last checkpoint is written (they draw meanwhile),
    with the last step's rows in them; the run's summary comes after they are drawn."""
    from torch_aitl.app.figures import FigureDrawer

    seen = []
    submit = FigureDrawer.submit

    def recording(self, requests):
        ckpt = tmp_path / "checkpoint.pt"
        seen.append(([r["kind"] for r in requests], requests[0]["tables"]["agnostic"]["lambda_dist"].shape,
                     load_checkpoint(str(ckpt))["step"] if ckpt.exists() else None))
        wait = submit(self, requests)

        def waiting():
            assert not (tmp_path / "summary.json").exists()
            return wait()

        return waiting

    monkeypatch.setattr(FigureDrawer, "submit", recording)
    overrides = ["steps=12", "teacher=agnostic", "logging.flush_seconds=3600", *FAST]  # checkpoints at steps 0 and 12
    summary = run(_compose(overrides), str(tmp_path))
    assert seen == [(["convergence", "curriculum"], (13, 2), 0)]  # steps 0-12 of 2 runs; the last checkpoint: step 0's
    assert summary["finished"] and load_checkpoint(str(tmp_path / "checkpoint.pt"))["step"] == 12
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    for kind in ("convergence", "curriculum"):
        (event,) = acc.Images(f"figures/{kind}")
        assert event.step == 12 and event.encoded_image_string[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(acc.Scalars("metrics/lambda_dist")) == 13


def _requests(tmp_path, log_dir=None):
    import numpy as np

    gen = np.random.default_rng(0)
    table = {c: gen.random((6, 3)) + 0.01 for c in ("lambda_dist", "mu_dist_T4", "mu_gap_grass")}
    requests = [{"kind": "convergence", "tables": {"assistive": table}, "mu_tasks": (4,), "features": ("grass",),
                 "path": str(tmp_path / "convergence.png"), "dpi": 40},
                {"kind": "curriculum", "task_tables": {"assistive": gen.integers(0, 8, (6, 3))}, "num_tasks": 8,
                 "path": str(tmp_path / "curriculum.png"), "dpi": 40}]
    if log_dir is not None:
        for r in requests:
            r["tensorboard"] = {"log_dir": str(log_dir), "tag": f"figures/{r['kind']}", "step": 5}
    return requests


def test_the_drawers_worker_writes_the_pngs_and_tensorboard_images_that_drawing_here_writes(tmp_path):
    import io

    import numpy as np
    from PIL import Image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torch_aitl.app.figures import FigureDrawer

    def drawn(where, worker):
        where.mkdir()
        drawer = FigureDrawer(2, worker=worker)
        try:
            sizes = drawer.submit(_requests(where, where / "tb"))()
        finally:
            drawer.close()
        acc = EventAccumulator(str(where / "tb"), size_guidance={"images": 0})
        acc.Reload()
        out = {}
        for (kind, size) in zip(("convergence", "curriculum"), sizes):
            png = (where / f"{kind}.png").read_bytes()
            (event,) = acc.Images(f"figures/{kind}")
            assert (event.width, event.height) == size and event.step == 5
            logged = np.asarray(Image.open(io.BytesIO(event.encoded_image_string)).convert("RGBA"))
            assert np.array_equal(logged, np.asarray(Image.open(io.BytesIO(png)).convert("RGBA")))  # the same pixels
            out[kind] = png
        return out

    assert drawn(tmp_path / "worker", True) == drawn(tmp_path / "here", False)


def test_a_drawer_whose_worker_died_draws_in_this_process(tmp_path):
    from torch_aitl.app.figures import FigureDrawer

    drawer = FigureDrawer(2)
    try:
        if drawer._pool is None:
            pytest.skip("no worker process on this platform")
        pid = drawer._pool.submit(os.getpid).result()
        assert pid != os.getpid()
        os.kill(pid, signal.SIGKILL)
        time.sleep(0.2)
        sizes = drawer.submit(_requests(tmp_path))()
    finally:
        drawer.close()
    assert all(w > 0 and h > 0 for w, h in sizes) and (tmp_path / "curriculum.png").stat().st_size > 0
