"""Rebuild the sixteen 500-agent datasets and check each against its committed card's SHA-256s.

    python benchmarks/rebuild_datasets.py --backend ray     # benchmarks/results/rebuild.{md,json}
    python benchmarks/rebuild_datasets.py --env HeteroCartPole-v0 --env HeteroMountainCar-v0 \
        --out benchmarks/results/epyc-avx512-bf16/rebuild   # some families, another CPU kind

Proves that the datasets are reproducible from the shipped policies on the kind of CPU that
built them (and, with ``--backend ray``, that a Ray build is the serial one byte for byte); on
another kind, it shows which are not. Replaces the local datasets (``--force``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from persim_agent.hardware import describe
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
    parser.add_argument("--env", action="append", choices=[f.env_id for f in families()],
                        help="only this family (repeatable; default all)")
    args = parser.parse_args()
    rows, cells = [], []
    for fam in (f for f in families() if not args.env or f.env_id in args.env):
        for policy in POLICY_NAMES:
            card = Path("datasets/cards") / f"{SHORT_NAMES[fam.env_id]}-{policy}.json"
            t0 = time.perf_counter()
            ds = datasets.build(fam.env_id, policy, 500, seed=0, force=True, progress=False,
                                backend=args.backend, address=args.address)
            seconds = time.perf_counter() - t0
            st = datasets.statistics(ds.spec.dataset_id)
            want = json.loads(card.read_text())
            # a card older than recipe_sha256 records the arrays' hash only
            match = all(st[k] == want[k] for k in ("sha256", "recipe_sha256") if k in want)
            cells.append({"dataset_id": ds.spec.dataset_id, "seconds": round(seconds, 1),
                          "sha256": st["sha256"], "card_sha256": want["sha256"],
                          "recipe_sha256": st["recipe_sha256"],
                          "card_recipe_sha256": want.get("recipe_sha256"),
                          "same": match})
            rows.append([ds.spec.dataset_id, f"{seconds:.0f}", st["sha256"][:16], st["recipe_sha256"][:16],
                         "yes" if match else "**no**"])
            print(rows[-1], flush=True)
    same = sum(c["same"] for c in cells)
    machine = describe()
    text = (f"# Rebuilt datasets against their cards (`python benchmarks/rebuild_datasets.py "
            f"{' '.join(sys.argv[1:])}`)\n\n{same} of {len(cells)} rebuilt datasets have their card's "
            f"SHA-256s, on {machine['cpu']} ({machine['isa']}).\n\n"
            + format_table(["dataset", "build s", "sha256", "recipe_sha256", "same as card"], rows) + "\n")
    print(text)
    write_json_atomic(args.out + ".json", {"backend": args.backend, "machine": machine, "datasets": cells})
    write_text_atomic(args.out + ".md", text)


if __name__ == "__main__":
    main()
