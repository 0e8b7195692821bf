"""Rebuild the twelve 500-agent datasets and check each against its committed card's SHA-256.

    python benchmarks/rebuild_datasets.py --backend ray     # benchmarks/results/rebuild.{md,json}

Proves that the datasets are reproducible from the shipped policies (and, with ``--backend ray``,
that a Ray build is the serial one byte for byte). Replaces the local datasets (``--force``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from persim_gym import datasets, families
from persim_core.backend import BACKENDS
from persim_core.files import write_json_atomic, write_text_atomic
from persim_gym.policies import POLICY_NAMES, SHORT_NAMES
from persim_core.tables import format_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=BACKENDS, default="serial")
    parser.add_argument("--address")
    parser.add_argument("--out", default="benchmarks/results/rebuild")
    args = parser.parse_args()
    rows, cells = [], []
    for fam in families():
        for policy in POLICY_NAMES:
            card = Path("datasets/cards") / f"{SHORT_NAMES[fam.env_id]}-{policy}.json"
            t0 = time.perf_counter()
            ds = datasets.build(fam.env_id, policy, 500, seed=0, force=True, progress=False,
                                backend=args.backend, address=args.address)
            seconds = time.perf_counter() - t0
            st = datasets.statistics(ds.spec.dataset_id)
            want = json.loads(card.read_text())["sha256"]
            cells.append({"dataset_id": ds.spec.dataset_id, "seconds": round(seconds, 1),
                          "sha256": st["sha256"], "card_sha256": want, "same": st["sha256"] == want})
            rows.append([ds.spec.dataset_id, f"{seconds:.0f}", st["sha256"][:16],
                         "yes" if st["sha256"] == want else "**no**"])
            print(rows[-1], flush=True)
    same = sum(c["same"] for c in cells)
    text = (f"# Rebuilt datasets against their cards (`python benchmarks/rebuild_datasets.py --backend "
            f"{args.backend}`)\n\n{same} of {len(cells)} rebuilt datasets have their card's SHA-256.\n\n"
            + format_table(["dataset", "build s", "sha256", "same as card"], rows) + "\n")
    print(text)
    write_json_atomic(args.out + ".json", {"backend": args.backend, "datasets": cells})
    write_text_atomic(args.out + ".md", text)


if __name__ == "__main__":
    main()
