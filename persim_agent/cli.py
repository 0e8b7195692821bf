"""The ``persim`` command: ``persim envs``, and the pipeline's subcommands as they land."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import persim_gym
from persim_gym.tables import format_table


def _cmd_envs(args: argparse.Namespace) -> int:
    rows = []
    for fam in persim_gym.families():
        for p in fam.params:
            rows.append([fam.env_id, p.name, p.default, p.train_range_str() if p.varied else "fixed",
                         p.valid_range_str(), p.doc])
    print(format_table(["environment", "parameter", "default", "training range", "valid range",
                        "meaning"], rows))
    return 0


def _cmd_policies_train(args: argparse.Namespace) -> int:
    from persim_gym import policies

    fam = persim_gym.family(args.env)
    which = args.which or [str(i) for i in range(len(fam.policy_training_agents))] + ["test"]
    for w in which:
        w = w if w == "test" else int(w)
        card = policies.train_policy(fam.env_id, w, seed=args.seed, max_steps=args.steps,
                                     init=args.init)
        print(format_table(["policy", "agent", "algo", "steps", "train s", "return (20 ep)"],
                           [[card.which, card.agent, card.algo, card.steps, card.train_seconds,
                             f"{card.return_mean:.1f} ± {card.return_std:.1f}"]]))
    return 0


def _cmd_policies_list(args: argparse.Namespace) -> int:
    import json

    from persim_gym import policies

    rows = []
    for card_path in sorted(policies.policy_dir().glob("*/*.json")):
        c = json.loads(card_path.read_text())
        rows.append([c["env_id"], c["which"], c["agent"], c["algo"], c["steps"], c["train_seconds"],
                     f"{c['return_mean']:.1f} ± {c['return_std']:.1f}", c["target"]])
    print(format_table(["environment", "policy", "agent", "algo", "steps", "train s",
                        "return (20 ep)", "target"], rows))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="persim", description=__doc__)
    parser.add_argument("--version", action="version", version=f"persim {persim_gym.__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    envs = sub.add_parser("envs", help="list the environments, their parameters and ranges")
    envs.set_defaults(func=_cmd_envs)

    pol = sub.add_parser("policies", help="the behaviour and test policies").add_subparsers(
        dest="policies_command", required=True)
    train = pol.add_parser("train", help="train logging policies (SB3) on the policy-training agents")
    train.add_argument("--env", required=True, help="environment id, e.g. HeteroCartPole-v0")
    train.add_argument("--which", nargs="*", help="policy-training agent indices and/or 'test' "
                       "(default: all of them and the test policy)")
    train.add_argument("--steps", type=int, help="step budget (default: the preset's)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--init", help="start from this saved policy (fine-tuning)")
    train.set_defaults(func=_cmd_policies_train)
    lst = pol.add_parser("list", help="the trained policies and their cards")
    lst.set_defaults(func=_cmd_policies_list)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, FileNotFoundError, FileExistsError) as e:
        print(f"persim: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
