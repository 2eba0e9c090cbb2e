"""The installed package: a wheel, installed (not editable) into a fresh virtual environment, runs
its console scripts from any directory, with the configs it ships.

The fresh environment gets the wheel only; its dependencies (torch, Hydra, ...) are this test
environment's, made visible by a ``.pth`` line (the clone itself is not: ``torch_aitl`` can only
come from the wheel).
"""

import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import numpy as np
import pytest

# About a minute (a wheel, a virtual environment, six processes): out of the default run; .ci/run runs it.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ("aitl-train", "aitl-fit", "aitl-scot", "aitl-demos", "aitl-report")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    dist = tmp / "dist"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(dist), str(ROOT)], capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = dist.glob("torch_aitl-*.whl")
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    install = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q",
                              str(wheel)], capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stderr[-3000:]
    work = tmp / "elsewhere"
    work.mkdir()
    return env_dir / "bin", work


def _run(bindir, work, *args, timeout=300):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    return subprocess.run([str(bindir / args[0]), *args[1:]], cwd=work, capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_the_package_comes_from_the_wheel_with_its_configs(installed):
    bindir, work = installed
    res = _run(bindir, work, "python", "-c", "import torch_aitl, torch_aitl.conf as c, importlib.resources as r; "
               "print(torch_aitl.__file__); print(sorted(p.name for p in r.files(c).iterdir()))")
    assert res.returncode == 0, res.stderr
    where, files = res.stdout.splitlines()
    assert str(ROOT) not in where and "site-packages" in where
    assert "config.yaml" in files and "fit.yaml" in files and "experiment" in files


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_console_script_answers_help(installed, script):
    bindir, work = installed
    res = _run(bindir, work, script, "--help")
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip()


def test_a_tiny_run_and_a_tiny_fit_from_another_directory(installed):
    bindir, work = installed
    run = _run(bindir, work, "aitl-train", "runs=2", "steps=3", "logging.figures=false", "logging.progress=false",
               "hydra.run.dir=run")
    assert run.returncode == 0, run.stderr[-3000:]
    assert (work / "run" / "metrics.csv").stat().st_size > 0
    # A fit of the car world's own expert demonstrations (written by the installed package).
    make = _run(bindir, work, "python", "-c",
                "import torch; from torch_aitl import make_car_world, sample_trajectories, save_demonstrations\n"
                "from torch_aitl.targets import expert_policy_for\n"
                "w = make_car_world(0); pi = expert_policy_for(w.mdp, w.true_reward(), kind='soft', scale=10.0)\n"
                "d = sample_trajectories(w.mdp, pi, w.task_starts([0, 1]).reshape(-1).repeat(4), horizon=w.horizon,\n"
                "                        generator=torch.Generator().manual_seed(0))\n"
                "save_demonstrations('D.npz', d)")
    assert make.returncode == 0, make.stderr[-3000:]
    fit = _run(bindir, work, "aitl-fit", "env=car", "demos=D.npz", "fit.max_iter=20", "logging.progress=false",
               "logging.figures=false", "hydra.run.dir=fit")
    assert fit.returncode == 0, fit.stderr[-3000:]
    assert np.load(work / "fit" / "reward.npz")["weights"].shape == (10,)
