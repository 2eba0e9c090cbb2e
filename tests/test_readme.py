"""The README's code runs as written: each section's ```python blocks, in order, as one script."""

import re
import warnings
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _section(title: str) -> list[str]:
    text = README.read_text()
    start = text.index(f"\n## {title}")
    end = text.find("\n## ", start + 1)
    body = text[start:end if end > 0 else None]
    return re.findall(r"```python\n(.*?)```", body, flags=re.S)


def _run(blocks, name):
    namespace: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's notices (unregistered env, version hints)
        for k, code in enumerate(blocks):
            exec(compile(code, f"README {name} snippet {k + 1}", "exec"), namespace)
    return namespace


def test_core_section_runs_and_gradient_matches(capsys):
    blocks = _section("The core")
    assert blocks
    ns = _run(blocks, "core")
    assert float((ns["g"] - ns["closed"]).abs().max()) < 1e-10
    assert "T7" in capsys.readouterr().out  # the rendering


def test_bring_your_own_mdp_section_runs(tmp_path, monkeypatch, capsys):
    pytest.importorskip("gymnasium")
    blocks = _section("Bring your own MDP")
    assert len(blocks) >= 9
    monkeypatch.chdir(tmp_path)  # the snippets write .npz files
    torch.set_default_dtype(torch.float32)  # as for a user (conftest's fixture restores float64)
    ns = _run(blocks, "bring-your-own-MDP")
    out = capsys.readouterr().out
    assert "unexpected arrays ['terminals']" in out
    assert "tensor([ 5,  7, 11, 12, 15])" in out and "tensor(0.1805)" in out
    assert out.count("True") >= 3 and "False" not in out.replace("[False, False, True]", "")
    assert ns["assistive"] < 0.25 * ns["agnostic"]


def test_neural_section_runs_and_its_gradient_check_holds(capsys):
    blocks = _section("Neural reward features")
    assert blocks
    ns = _run(blocks, "neural")
    assert ns["learner"].t == 2  # the step ran
    printed = re.search(r"tensor\(([-0-9.e+]+)", capsys.readouterr().out).group(1)
    assert float(printed) < 1e-10  # autograd == -J^T (rho^pi - rho^xi)
