"""A simulator's first N ensemble members saved as a model of their own, to plan with fewer
members of the same training (issue 31: how much of a 5-member simulator's return is its ensemble).

    python benchmarks/slice_members.py runs/hc-pure-150ep-step /tmp/hc150-m2 --members 2
    persim eval reward --model /tmp/hc150-m2 --optimizer icem --units 10,11,12,13,14 --episodes 1 \
        --lockstep 5 --json benchmarks/results/hc-schedule/diagnosis-pure-150ep-first-2-members.json
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from persim_agent import PersonalizedSimulator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("out")
    ap.add_argument("--members", type=int, default=2)
    args = ap.parse_args()
    sim = PersonalizedSimulator.load(args.model)
    if not 1 <= args.members <= sim.members:
        raise SystemExit(f"--members must be in 1..{sim.members}, got {args.members}")
    with torch.no_grad():   # every weight holds its members along its first dimension
        for module in sim.model.modules():
            for name, p in list(module._parameters.items()):
                if p is not None:
                    module._parameters[name] = torch.nn.Parameter(p.data[:args.members].clone())
    sim.model.members = args.members
    sim.preset = dataclasses.replace(sim.preset, ensemble=args.members, snapshots=1)
    print(f"wrote {sim.save(args.out)}: members 0-{args.members - 1} of {args.model}")


if __name__ == "__main__":
    main()
