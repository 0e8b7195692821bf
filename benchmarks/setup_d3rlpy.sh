#!/usr/bin/env bash
# One command for the BCQ / CQL baselines' own environment (benchmarks/augment_offline.py):
# d3rlpy 2.8.1 pins gymnasium==1.0.0, on which persim does not import, so it is installed into
# .venv-d3rlpy without its pins, on top of this project's packages (--system-site-packages).
#
#     bash benchmarks/setup_d3rlpy.sh && .venv-d3rlpy/bin/python benchmarks/augment_offline.py --help
set -euo pipefail
cd "$(dirname "$0")/.."
python -m venv --system-site-packages .venv-d3rlpy
.venv-d3rlpy/bin/pip install -q --no-deps d3rlpy==2.8.1
.venv-d3rlpy/bin/pip install -q "gym>=0.26" structlog dataclasses-json colorama click scikit-learn h5py
.venv-d3rlpy/bin/pip install -q --no-deps -e .
.venv-d3rlpy/bin/python -c "import d3rlpy, gymnasium, persim_gym; print('d3rlpy', d3rlpy.__version__, 'beside gymnasium', gymnasium.__version__)"
