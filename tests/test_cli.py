"""The command lines' own errors and help (torch_aitl.app.cli): Hydra's errors in one line with exit
status 2, and every option's meaning in ``--help``."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
TEACHERS = "agnostic, assistive"


def _run(module: str, argv: list[str], capsys, monkeypatch) -> tuple[int, str, str]:
    """``module.main()`` in this process with the command line ``argv``: (exit status, stdout, stderr)."""
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", [module, *argv])
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(module).main()
    out = capsys.readouterr()
    return exit_.value.code, out.out, out.err


@pytest.mark.parametrize("module, argv, message", [
    ("torch_aitl.app.train", ["teacher=nonexistent"],
     f"teacher=nonexistent is invalid; expected an option of teacher: one of [{TEACHERS}, "),
    ("torch_aitl.app.train", ["env=nowhere"], "env=nowhere is invalid; expected an option of env: one of [binaryworld, car,"),
    ("torch_aitl.app.train", ["-m", "teacher=assistive,nonexistent"], "teacher=nonexistent is invalid; expected an option"),
    ("torch_aitl.app.train", ["foo=1"], "foo=1 is invalid; expected a key of the config: one of [steps, runs, seed,"),
    ("torch_aitl.app.train", ["env=npz", "env.path=M.npz", "env.gamma=0.5"],
     "env.gamma=0.5 is invalid; expected a key of env=npz: one of [name, path, true_weights, tasks, horizon]"),
    ("torch_aitl.app.train", ["learner.etaa=0.1"], "learner.etaa=0.1 is invalid; expected a key of learner=mce_irl: one of [name, eta,"),
    ("torch_aitl.app.train", ["steps=["], "steps=[ is not an override (no viable alternative at input '['); expected key=value"),
    ("torch_aitl.app.fit", ["demos=D.npz", "fit.iters=3"], "fit.iters=3 is invalid; expected a key of fit: one of [state_action,"),
    ("torch_aitl.app.scot", ["env=nowhere"], "env=nowhere is invalid; expected an option of env"),
    ("torch_aitl.app.demos", ["n=["], "n=[ is not an override"),
])
def test_hydra_errors_are_one_line_and_exit_2(module, argv, message, capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(module, argv, capsys, monkeypatch)
    assert code == 2
    assert err.startswith(f"error: {message}"), err
    assert err.count("\n") == 1 and out == ""
    assert os.environ.get("HYDRA_FULL_ERROR") is None  # the command's setting does not outlive it
    assert list(tmp_path.iterdir()) == []  # nothing written for a command line that was refused


def test_hydra_full_error_keeps_hydras_own_exception(monkeypatch, tmp_path):
    """A user who sets HYDRA_FULL_ERROR=1 gets Hydra's exception and its trace, as Hydra documents."""
    from hydra.errors import MissingConfigException

    from torch_aitl.app import train

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HYDRA_FULL_ERROR", "1")
    monkeypatch.setattr(sys, "argv", ["train.py", "teacher=nonexistent"])
    with pytest.raises(MissingConfigException):
        train.main()


def test_the_real_command_prints_one_line():
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "foo=1"], capture_output=True, text=True,
                         timeout=120, env={k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"})
    assert res.returncode == 2
    assert res.stderr.splitlines() == [res.stderr.strip()] and res.stderr.startswith("error: foo=1 is invalid")


def _leaf_keys(cfg) -> list[str]:
    def walk(node, prefix):
        if isinstance(node, dict) and node and "_target_" not in node:
            for k, v in node.items():
                yield from walk(v, f"{prefix}{k}.")
        else:
            yield prefix[:-1]
    raw = OmegaConf.to_container(cfg, resolve=False)
    raw.pop("hydra", None)
    return list(walk(raw, ""))


@pytest.mark.parametrize("module, config_name, argv", [
    ("torch_aitl.app.train", "config", []),
    ("torch_aitl.app.train", "config", ["teacher=curriculum", "env=npz", "reward=mlp"]),
    ("torch_aitl.app.fit", "fit", ["env=seals"]),
])
def test_help_describes_every_key_of_the_composed_config(module, config_name, argv, capsys, monkeypatch, tmp_path):
    from torch_aitl.app.config import compose

    monkeypatch.chdir(tmp_path)
    code, out, _ = _run(module, [*argv, "--help"], capsys, monkeypatch)
    assert code == 0
    head, _, options = out.partition("== Options")
    assert "== Groups (group=option) ==" in head and "teacher: agnostic, assistive," in head
    options, _, footer = options.partition("\n\nExit status:")
    lines = {line.split("=", 1)[0].strip(): line for line in options.splitlines()[1:] if "=" in line}
    keys = _leaf_keys(compose(argv, config_name=config_name))
    assert keys and sorted(lines) == sorted(keys)
    undocumented = [k for k, line in lines.items() if len(line.split(None, 1)) < 2]
    assert undocumented == []
    assert footer  # the exit statuses


def test_help_shows_the_chosen_options_values(capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    _, out, _ = _run("torch_aitl.app.train", ["teacher=curriculum", "steps=7", "--help"], capsys, monkeypatch)
    assert "  steps=7 " in out
    assert any(line.split()[0] == "teacher.variant=cur" and "CUR" in line for line in out.splitlines() if line.strip())
    _, out, _ = _run("torch_aitl.app.demos", ["--help"], capsys, monkeypatch)
    assert out.startswith("aitl-demos: ") and "  out=" in out
