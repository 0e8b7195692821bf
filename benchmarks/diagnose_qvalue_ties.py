"""Why a `pure*` dataset built on another kind of CPU has other arrays: the DQN behaviour policies'
Q-values at the dataset's states, and how close the best two come (a relative gap within rounding
flips the action when the last bits of a matmul differ).

    python benchmarks/diagnose_qvalue_ties.py persim/mountaincar/pure-v0 persim/cartpole/pure-eps40-v0
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from persim_gym import datasets, family
from persim_gym.policies import load_policy
from persim_core.tables import format_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset_ids", nargs="+")
    args = ap.parse_args()
    torch.set_num_threads(1)   # as a build acts
    rows = []
    for dataset_id in args.dataset_ids:
        data = datasets.load_transitions(dataset_id)
        fam = family(data.env_id)
        gaps = []
        for unit, agent in enumerate(data.units):
            policy = load_policy(data.env_id, fam.nearest(agent, fam.policy_training_agents))
            with torch.no_grad():
                q = np.sort(policy.q_net(torch.as_tensor(data.obs[data.unit == unit])).numpy(), axis=1)
            gaps.append(((q[:, -1] - q[:, -2]) / np.abs(q[:, -1]).clip(1e-9)).min())
        g = np.array(gaps)
        rows.append([dataset_id, len(g), f"{g.min():.1e}", int((g == 0).sum()), int((g < 1e-6).sum()),
                     int((g < 1e-5).sum())])
    print(format_table(["dataset", "units", "smallest relative gap", "units with a tie",
                        "units with a gap < 1e-6", "< 1e-5"], rows))


if __name__ == "__main__":
    main()
