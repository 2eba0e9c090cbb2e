"""The batched sweep launcher (``hydra/launcher=batched``, the default for ``-m``): a sweep's jobs
run as one program, and each job's directory holds what the job run alone writes, row for row;
an interrupted batched sweep checkpoints every job, exits 128 + signal, and each job resumes
alone. Also: what a run imports (no ``torch._dynamo``; no matplotlib without figures).
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import wait_for_checkpoint
from hydra import compose, initialize_config_dir

from torch_aitl.app.launcher import _groups, batch_key
from torch_aitl.app.checkpoints import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
FAST = ["runs=2", "logging.progress=false", "learner.init.method=gradient", "learner.init.iters=10"]


def _train(cwd, *args, **kw):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env=ENV, **kw)


def _compose(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=overrides)


def test_jobs_batch_when_they_differ_only_in_teacher_init_tasks_seed_or_learner():
    base = ["steps=5", *FAST]
    keys = [batch_key(_compose([*base, *ov])) for ov in (
        ["teacher=assistive"], ["teacher=agnostic"], ["seed=3", "init_tasks=[0]"], ["learner.eta=0.1"],
        ["env.gamma=0.95"], ["steps=6"])]
    assert keys[0] == keys[1] == keys[2] == keys[3]
    assert keys[4] != keys[0] and keys[5] != keys[0] and keys[4] != keys[5]
    assert batch_key(_compose([*base, "resume=/somewhere"])) is None  # a resume runs alone
    assert _groups(["a", None, "b", "a", None, "b"]) == [[0, 3], [1], [2, 5], [4]]


def _files(d):
    return sorted(p.name for p in Path(d).iterdir())


# Long enough (in steps, not in time) that a signal sent after the first checkpoints lands mid-run.
ARGS = ["steps=200", "logging.flush_every=10", "logging.flush_seconds=0", *FAST]  # a checkpoint every 10 steps


@pytest.fixture(scope="module")
def sweep_and_alone(tmp_path_factory):
    """A two-job batched sweep, and each of its jobs run alone."""
    base = tmp_path_factory.mktemp("sweep")
    sweep = base / "sweep"
    res = _train(base, "-m", f"hydra.sweep.dir={sweep}", "teacher=assistive,agnostic", *ARGS)
    assert res.returncode == 0, res.stderr
    for job, teacher in ((0, "assistive"), (1, "agnostic")):
        assert _train(base, f"hydra.run.dir={base / f'alone{job}'}", f"teacher={teacher}", *ARGS).returncode == 0
    return base, res


def test_a_batched_sweep_equals_its_jobs_run_alone_row_for_row(sweep_and_alone):
    base, res = sweep_and_alone
    sweep = base / "sweep"
    assert "Jobs #0, #1: one batched program" in res.stdout  # the launcher's log line
    assert [line for line in res.stdout.splitlines() if line.startswith("outputs:")] == [
        f"outputs: {sweep / '0'}", f"outputs: {sweep / '1'}"]
    for job, teacher in ((0, "assistive"), (1, "agnostic")):
        d, alone = sweep / str(job), base / f"alone{job}"
        assert _files(d) == _files(alone) == [".hydra", ".lock", "checkpoint.pt", "convergence.png", "curriculum.png",
                                              "metrics.csv", "summary.json", "tb"]
        assert (d / "metrics.csv").read_bytes() == (alone / "metrics.csv").read_bytes()
        assert (d / ".hydra" / "config.yaml").read_text() == (alone / ".hydra" / "config.yaml").read_text()
        assert f"- teacher={teacher}" in (d / ".hydra" / "overrides.yaml").read_text()  # Hydra's sweep spelling
        got, want = (json.loads((x / "summary.json").read_text()) for x in (d, alone))
        for k in ("wall_seconds", "loop_seconds"):
            got.pop(k), want.pop(k)
        assert got == want
        assert list((d / "tb").iterdir())
        assert load_checkpoint(str(d / "checkpoint.pt"))["step"] == 200


def test_the_paper_sweep_batches_and_its_report_still_runs(tmp_path):
    sweep = tmp_path / "paper"
    res = _train(tmp_path, "-m", "experiment=paper", f"hydra.sweep.dir={sweep}", "steps=3", "logging.figures=false",
                 "logging.tensorboard=false", *FAST)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in sweep.iterdir()) == ["0", "1", "2", "3", "4", "5", "multirun.yaml", "paper"]
    assert "paper report" in res.stdout and (sweep / "paper" / "table.md").exists()


def test_an_interrupted_batched_sweep_checkpoints_every_job_and_resumes_as_one_program(tmp_path, sweep_and_alone):
    base, _ = sweep_and_alone
    sweep = tmp_path / "sweep"
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), "-m", f"hydra.sweep.dir={sweep}",
                             "teacher=assistive,agnostic", *ARGS, "logging.figures=false"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    wait_for_checkpoint(sweep / "1" / "checkpoint.pt", 10, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    steps = [load_checkpoint(str(sweep / str(j) / "checkpoint.pt"))["step"] for j in (0, 1)]
    assert steps[0] == steps[1] < 200  # both stopped at the same step, neither finished
    assert not any((sweep / str(j) / "summary.json").exists() for j in (0, 1))
    assert out.count("interrupted (SIGTERM)") == 2 and f"-m resume={sweep} " in out
    # The jobs' own directories, as a sweep: they stopped together, so they resume as one program again.
    res = _train(tmp_path, "-m", f"resume={sweep / '0'},{sweep / '1'}", "logging.figures=true")
    assert res.returncode == 0, res.stderr
    assert "Jobs #0, #1: one batched program" in res.stdout + res.stderr
    for j in (0, 1):
        assert (sweep / str(j) / "metrics.csv").read_bytes() == (base / f"alone{j}" / "metrics.csv").read_bytes()
        summary = json.loads((sweep / str(j) / "summary.json").read_text())
        assert summary["processes"] == 2 and summary["finished"]
        assert (sweep / str(j) / "convergence.png").exists()
    assert not (tmp_path / "multirun").exists()  # the resumed jobs wrote into their own directories only
    # The sweep resumed as a sweep: every job already finished, nothing changes.
    before = {j: (sweep / str(j) / "metrics.csv").read_bytes() for j in (0, 1)}
    res = _train(tmp_path, "-m", f"resume={sweep}")
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("already finished") == 2
    assert before == {j: (sweep / str(j) / "metrics.csv").read_bytes() for j in (0, 1)}


def test_a_batched_group_with_a_bad_config_runs_nothing(tmp_path):
    sweep = tmp_path / "sweep"
    res = _train(tmp_path, "-m", f"hydra.sweep.dir={sweep}", "learner.eta=0.5,-1", "steps=3", *FAST)
    assert res.returncode == 2 and "learner.eta" in res.stderr and "Traceback" not in res.stderr
    assert not (sweep / "0").exists() and not (sweep / "1").exists()


def _modules_after_run(tmp_path, *overrides):
    """Which of torch._dynamo, matplotlib and TensorBoard's writer (``torch.utils.tensorboard``, with
    ``absl``) a train.py process had imported when it exited."""
    code = ("import atexit, runpy, sys\n"
            "atexit.register(lambda: print('MODULES', *(int(m in sys.modules) for m in ('torch._dynamo', 'matplotlib', "
            "'torch.utils.tensorboard', 'absl'))))\n"
            f"sys.argv = ['train.py', *{list(overrides)!r}]\n"
            f"runpy.run_path({str(ROOT / 'train.py')!r}, run_name='__main__')\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300, env=ENV)
    assert res.returncode == 0, res.stderr
    line = [x for x in res.stdout.splitlines() if x.startswith("MODULES")][-1]
    return tuple(bool(int(v)) for v in line.split()[1:])


def test_the_default_run_imports_neither_dynamo_nor_matplotlib_without_figures(tmp_path):
    # The default initial fit (Newton, no torch.optim): no torch._dynamo; no figures: no matplotlib.
    dynamo, mpl, tb_writer, _ = _modules_after_run(tmp_path, f"hydra.run.dir={tmp_path / 'a'}", "steps=3", "runs=2",
                                                      "logging.progress=false", "logging.figures=false")
    assert not dynamo and not mpl
    assert tb_writer  # TensorBoard's events are written by its SummaryWriter
    assert any((tmp_path / "a" / "tb").iterdir())


def test_a_paper_sweep_with_figures_draws_them_all(tmp_path):
    # Every job's figures and the report's are there, and the batched jobs never compile anything.
    sweep = tmp_path / "paper"
    dynamo, mpl, _, _ = _modules_after_run(tmp_path, "-m", "experiment=paper", f"hydra.sweep.dir={sweep}",
                                           "steps=3", *FAST)
    assert not dynamo and mpl
    for job in range(6):
        assert all((sweep / str(job) / name).stat().st_size > 0 for name in ("convergence.png", "curriculum.png"))
    assert all((sweep / "paper" / name).stat().st_size > 0 for name in ("figure2.png", "figure3.png", "table.md"))


def test_a_tabular_sweep_too_big_to_batch_runs_one_job_at_a_time(tmp_path):
    """The launcher sizes worlds the config cannot (``env=npz``) by building them: two jobs that
    alone fit the memory (patched to 1.1 GiB) but together do not run one at a time, not refused."""
    from test_cli_worlds import write_world

    world = write_world(tmp_path / "M.npz")
    sweep = tmp_path / "sweep"
    args = ["-m", "seed=1,2", "env=npz", f"env.path={world}", "teacher=assistive", "steps=3", f"hydra.sweep.dir={sweep}",
            "logging.figures=false", "logging.tensorboard=false", *FAST]
    code = ("import runpy, sys; import torch_aitl.app.resources as r; r.available_memory = lambda: int(1.1 * 2**30)\n"
            f"sys.argv = ['train.py', *{args!r}]\n"
            f"runpy.run_path({str(ROOT / 'train.py')!r}, run_name='__main__')\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300, env=ENV)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "one batched program" not in res.stderr + res.stdout
    for job in ("0", "1"):
        assert (sweep / job / "summary.json").exists()
    smaller = code.replace("1.1 * 2**30", "0.5 * 2**30").replace(f"hydra.sweep.dir={sweep}", f"hydra.sweep.dir={sweep}-2")
    alone = subprocess.run([sys.executable, "-c", smaller], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300, env=ENV)
    assert alone.returncode == 2 and "GiB available" in alone.stderr  # alone too big: refused, naming runs
