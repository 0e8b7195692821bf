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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="persim", description=__doc__)
    parser.add_argument("--version", action="version", version=f"persim {persim_gym.__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    envs = sub.add_parser("envs", help="list the environments, their parameters and ranges")
    envs.set_defaults(func=_cmd_envs)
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
