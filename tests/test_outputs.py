"""Results are never overwritten, bad inputs fail in one line, and the commands' small conveniences.

Every case drives the real command in a subprocess (``train.py``, ``python -m torch_aitl.app.<name>``).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from test_cli_worlds import QUIET, grid_mdp, run, write_world
from torch_aitl.envs.tabular import TabularWorld
from torch_aitl.mdp_io import save_mdp

TINY = ["runs=2", "steps=3", "logging.figures=false", "logging.progress=false"]


def _one_line_error(res: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    assert res.returncode == code, res.stderr[-3000:]
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------------ no output replaced


def test_a_finished_run_directory_is_refused_and_overwrite_replaces_it_completely(tmp_path):
    out = tmp_path / "run"
    first = run([*TINY, f"hydra.run.dir={out}"], tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    assert first.stdout.splitlines()[-2].startswith("done: assistive x2 runs, 3 steps, final ||lambda - lambda*||")
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != ".lock"}
    events = sorted((out / "tb").iterdir())

    again = run([*TINY, "seed=7", f"hydra.run.dir={out}"], tmp_path)
    _one_line_error(again, 2, str(out), "holds a run", f"resume={out}", "overwrite=true")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != ".lock"} == before  # untouched
    assert sorted((out / "tb").iterdir()) == events

    replaced = run([*TINY, "seed=7", "overwrite=true", f"hydra.run.dir={out}"], tmp_path)
    assert replaced.returncode == 0, replaced.stderr[-3000:]
    assert not set(events) & set((out / "tb").iterdir())  # no old event file beside the new ones
    assert (out / "metrics.csv").read_bytes() != before["metrics.csv"]
    contradiction = run([*TINY, f"resume={out}", "overwrite=true"], tmp_path)
    _one_line_error(contradiction, 2, "overwrite=true and resume=")


def test_four_fits_started_together_write_four_directories(tmp_path):
    world = write_world(tmp_path / "M.npz")
    demos = tmp_path / "D.npz"
    made = subprocess.run([sys.executable, "-m", "torch_aitl.app.demos", "env=npz", f"env.path={world}", "n=20",
                           f"out={demos}"], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={"PYTHONPATH": str(Path(__file__).resolve().parents[1]), "PATH": "/usr/bin:/bin"})
    assert made.returncode == 0, made.stderr[-3000:]
    cmd = [sys.executable, "-m", "torch_aitl.app.fit", "env=npz", f"env.path={world}", f"demos={demos}",
           "fit.max_iter=5", "logging.progress=false", "logging.figures=false", "logging.tensorboard=false"]
    env = {"PYTHONPATH": str(Path(__file__).resolve().parents[1]), "PATH": "/usr/bin:/bin"}
    procs = [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for _ in range(4)]
    results = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [r[1][-2000:] for r in results]
    dirs = [r[0].strip().splitlines()[-1].removeprefix("outputs: ") for r in results]
    assert len(set(dirs)) == 4
    assert all((Path(d) / "summary.json").exists() for d in dirs)


def test_a_fit_or_scot_directory_that_holds_outputs_is_refused(tmp_path):
    world = write_world(tmp_path / "M.npz")
    demos = tmp_path / "D.npz"
    assert run(["env=npz", f"env.path={world}", "n=10", f"out={demos}"], tmp_path,
               module="torch_aitl.app.demos").returncode == 0
    fit = ["env=npz", f"env.path={world}", f"demos={demos}", "fit.max_iter=5", "logging.progress=false",
           f"hydra.run.dir={tmp_path / 'fit'}"]
    assert run(fit, tmp_path, module="torch_aitl.app.fit").returncode == 0
    _one_line_error(run(fit, tmp_path, module="torch_aitl.app.fit"), 2, "holds a fit", "overwrite=true")
    scot = ["random_sets=1", f"hydra.run.dir={tmp_path / 'fit'}"]  # the car world: refused before any work
    _one_line_error(run(scot, tmp_path, module="torch_aitl.app.scot"), 2, "holds SCOT's outputs")


def test_demonstrations_are_written_once_and_are_the_experts(tmp_path):
    world = write_world(tmp_path / "M.npz")
    out = tmp_path / "D.npz"
    args = ["env=npz", f"env.path={world}", "n=40", "horizon=6", "seed=3", f"out={out}"]
    res = run(args, tmp_path, module="torch_aitl.app.demos")
    assert res.returncode == 0, res.stderr[-3000:]
    with np.load(out) as f:
        states, actions, lengths = f["states"], f["actions"], f["lengths"]
    assert states.shape == (40, 7) and actions.shape == (40, 6) and (lengths == 6).all()  # no terminal state
    assert set(states[:, 0].tolist()) <= {0, 2, 6}  # the world's start states
    # The expert heads for the goal (reward +1) and avoids the lava: it is no uniform policy.
    assert np.isin(states[:, 1:], [3, 4]).mean() < 0.15 and (states[:, -1] == 8).mean() > 0.5
    _one_line_error(run(args, tmp_path, module="torch_aitl.app.demos"), 2, "exists", "overwrite=true")


# ---------------------------------------------------------------------------- reports


def test_a_report_of_a_path_that_is_not_a_sweep_fails_in_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    for module, path, needle in (("torch_aitl.app.report", tmp_path / "nonexistent", "not a directory"),
                                 ("torch_aitl.app.comparison", tmp_path / "empty", "holds no sweep jobs")):
        _one_line_error(run([str(path)], tmp_path, module=module), 2, needle)
    assert not (tmp_path / "empty" / "teachers").exists()


def test_each_paper_sweep_gets_its_own_directory():
    from hydra import compose, initialize_config_dir

    root = Path(__file__).resolve().parents[1]
    with initialize_config_dir(config_dir=str(root / "conf"), version_base="1.3"):
        for preset in ("paper", "teachers"):
            cfg = compose("config", overrides=[f"experiment={preset}"], return_hydra_config=True)
            raw = cfg.hydra.sweep._get_node("dir")._value()  # the interpolation as written, before the clock
            assert "${now:" in raw and "${aitl_pid:}" in raw and raw.startswith(f"multirun/{preset}/")


# ------------------------------------------------------------------------ resources, bad files


def _npz(tmp_path, name, **changes) -> Path:
    path = write_world(tmp_path / name)
    with np.load(path) as f:
        arrays = dict(f)
    arrays.update(changes)
    np.savez(path, **arrays)
    return path


def test_a_default_horizon_that_would_be_absurd_is_refused_at_once(tmp_path):
    near_one = _npz(tmp_path, "G.npz", gamma=np.array(0.99999))
    t0 = time.perf_counter()
    line = _one_line_error(run(["env=npz", f"env.path={near_one}", *TINY], tmp_path), 2, "env.horizon", "1e-3")
    assert "690" in line  # the horizon it would have taken: log(1e-3) / log(0.99999) = 690772 steps
    huge = run(["env=npz", f"env.path={write_world(tmp_path / 'M.npz')}", "env.horizon=1000000000", *TINY], tmp_path)
    _one_line_error(huge, 2, "env.horizon=1000000000", "100000")
    assert time.perf_counter() - t0 < 60  # two processes, each refused before any computation
    from torch_aitl.config import ConfigError, validate
    from torch_aitl.experiment import build_experiment

    undiscounted = {"env": {"name": "npz", "path": str(_npz(tmp_path, "U.npz", gamma=np.array(1.0)))},
                    "init_tasks": [], "runs": 2, "steps": 3}
    with pytest.raises(ConfigError, match=r"env.horizon.*gamma = 1"):
        validate(undiscounted)
    # With a horizon the same file teaches on the H-step model (finite values at discount 1).
    finite = {**undiscounted, "env": {**undiscounted["env"], "horizon": 8}, "learner": {"horizon": "finite"}}
    validate(finite)
    exp = build_experiment(finite)
    exp.run()
    assert exp.t == 3 and torch.isfinite(exp.learner.params).all()


def test_every_bad_file_gets_one_line_naming_it(tmp_path):
    from torch_aitl.config import ConfigError, validate

    good = write_world(tmp_path / "M.npz")
    truncated = tmp_path / "T.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    nan, inf = np.array([[0.0, 1.0]] * 9), np.array([[0.0, 1.0]] * 9)
    nan[4, 1], inf[2, 0] = np.nan, np.inf
    cases = {
        truncated: "readable",
        _npz(tmp_path, "V.npz", gamma=np.array([0.9, 0.9])): "0-d `gamma`",
        _npz(tmp_path, "N.npz", features=nan): "features[4, 1] = nan",
        _npz(tmp_path, "I.npz", features=inf): "features[2, 0] = inf",
    }
    for path, needle in cases.items():  # the check train.py runs first, in this process
        with pytest.raises(ConfigError) as err:
            validate({"env": {"name": "npz", "path": str(path)}, "init_tasks": []})
        assert f"env.path={str(path)!r}" in str(err.value) and needle in str(err.value) and "\n" not in str(err.value)
    # and the command itself: one line, exit 2, no traceback
    _one_line_error(run(["env=npz", f"env.path={truncated}", *TINY], tmp_path), 2, "readable")


def test_a_grid_shape_that_leaves_states_out_is_refused(tmp_path):
    mdp = grid_mdp()
    with pytest.raises(ValueError, match=r"grid_shape: \(2, 3\) covers states 0..5 of 9.*state 6 is not"):
        TabularWorld(mdp, ("goal", "lava"), ((0, 2, 6),), torch.tensor([1.0, -1.0]), 5, grid_shape=(2, 3))
    path = tmp_path / "M.npz"
    save_mdp(path, mdp)
    with np.load(path) as f:
        arrays = dict(f)
    np.savez(path, **arrays, true_weights=np.array([1.0, -1.0]), grid_shape=np.array([2, 3]))
    res = run(["env=npz", f"env.path={path}", *TINY, *QUIET], tmp_path)
    assert res.returncode == 2 and "grid_shape" in res.stderr, res.stderr[-3000:]
