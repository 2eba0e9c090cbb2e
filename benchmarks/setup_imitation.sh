#!/usr/bin/env bash
# Install HumanCompatibleAI's imitation, benchmark 4's baseline, in its own virtual environment:
# it pulls in stable-baselines3, gymnasium, sacred, ... and a torch of its own, none of which
# torch-aitl needs. Pin torch first so pip does not fetch a different (CUDA) build.
#
#   bash benchmarks/setup_imitation.sh [VENV_DIR]       (default: benchmarks/.venv-imitation)
#   python -m benchmarks.run --imitation-python benchmarks/.venv-imitation/bin/python
set -euo pipefail
venv="${1:-$(dirname "$0")/.venv-imitation}"
python3 -m venv "$venv"
"$venv/bin/pip" install torch==2.13.0
"$venv/bin/pip" install imitation
"$venv/bin/python" -c "import imitation.algorithms.mce_irl as m, imitation; print('imitation', imitation.__version__, 'ok')"
