"""torch-aitl against imitation's mce_partition_fh / mce_occupancy_measures (skips without the imitation venv)."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CANDIDATES = [os.environ.get("TORCH_AITL_IMITATION_PYTHON", ""), os.path.join(ROOT, "benchmarks", ".venv-imitation", "bin", "python"),
              "/work/venv-imitation/bin/python"]
PYTHON = next((p for p in CANDIDATES if p and os.path.exists(p)), None)


@pytest.mark.slow
@pytest.mark.skipif(PYTHON is None, reason="no imitation venv (bash benchmarks/setup_imitation.sh)")
def test_finite_horizon_agrees_with_imitation_and_fits_from_its_files(tmp_path):
    out = tmp_path / "agree.json"
    subprocess.run([PYTHON, "-m", "benchmarks.imitation_agreement", "--quick", "--json", str(out)], cwd=ROOT, check=True,
                   env={**os.environ, "PYTHONPATH": ROOT}, capture_output=True, timeout=600)
    res = json.loads(out.read_text())
    assert {r["gamma"] for r in res["agreement"]} == {0.5, 0.9, 0.99, 1.0}
    assert res["worst"] < 1e-10
    random_fit = [f for f in res["fits"] if f["env"].startswith("RandomTransition")]
    assert random_fit and random_fit[0]["newton_mu_gap"] < 1e-8
