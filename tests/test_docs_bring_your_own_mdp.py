"""Every snippet of docs/bring_your_own_mdp.md runs, in order, as one script."""

import re
import warnings
from pathlib import Path

import pytest
import torch

DOC = Path(__file__).resolve().parents[1] / "docs" / "bring_your_own_mdp.md"


def test_snippets_run(tmp_path, monkeypatch, capsys):
    pytest.importorskip("gymnasium")
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) >= 8
    monkeypatch.chdir(tmp_path)  # the snippets write .npz files
    torch.set_default_dtype(torch.float32)  # as for a user (conftest's fixture restores float64)
    namespace: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's notices (unregistered env, version hints)
        for k, code in enumerate(blocks):
            exec(compile(code, f"{DOC.name} snippet {k + 1}", "exec"), namespace)
    out = capsys.readouterr().out
    assert "unexpected arrays ['terminals']" in out
    assert "tensor([ 5,  7, 11, 12, 15])" in out and "tensor(0.1805)" in out
    assert out.count("True") >= 3 and "False" not in out.replace("[False, False, True]", "")
