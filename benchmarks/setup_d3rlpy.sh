#!/usr/bin/env bash
# d3rlpy for the BCQ / CQL baselines (benchmarks/augment_offline.py), installed into whichever
# python is active (a virtualenv or the system's), beside persim, which must be installed first:
#
#     pip install torch==2.13.0 -e . && bash benchmarks/setup_d3rlpy.sh
#     python benchmarks/augment_offline.py --help
#
# d3rlpy 2.8.1 declares gymnasium==1.0.0, so pip's resolver refuses it beside persim's
# gymnasium>=1.1. It is therefore installed with --no-deps, then its other requirements, read from
# its own metadata, under benchmarks/d3rlpy-constraints.txt, which keeps gymnasium >= 1.1.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
constraints="$here/d3rlpy-constraints.txt"
python -c "import persim_gym, persim_agent" 2>/dev/null || {
    echo "setup_d3rlpy.sh: persim is not installed in $(command -v python); first: pip install torch==2.13.0 -e ." >&2
    exit 1
}
python -m pip install -q --no-deps -c "$constraints" d3rlpy
# d3rlpy's requirements except its gymnasium pin; "gymnasium" stays, bounded by the constraints
reqs="$(python - <<'PY'
from importlib.metadata import requires
from packaging.requirements import Requirement
names = []
for line in requires("d3rlpy") or []:
    req = Requirement(line)
    if req.marker is None or req.marker.evaluate({"extra": ""}):
        names.append(req.name if req.name == "gymnasium" else str(req))
print("\n".join(names))
PY
)"
mapfile -t reqs <<<"$reqs"
python -m pip install -q -c "$constraints" "${reqs[@]}"
echo "(a pip note that d3rlpy 2.8.1 requires gymnasium==1.0.0 is that pin, overridden on purpose)"
python -c "import d3rlpy, gymnasium, persim_gym; print('d3rlpy', d3rlpy.__version__, 'beside gymnasium', gymnasium.__version__, 'in', __import__('sys').prefix)"
