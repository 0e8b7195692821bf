"""One vocabulary across the commands: every subcommand's --help is walked, each flag shown in
two or more commands must say the one thing the table below gives it, inputs are named flags (no
positional ids), and the old spellings work, warn and are no longer shown."""

from __future__ import annotations

import argparse
import re

import pytest

from persim_agent.cli import build_parser

#: flag -> what it means wherever it appears (a pattern its help must match in every command)
VOCABULARY = {
    "--threads": r"torch CPU threads",
    "--env": r"environment id",
    "--dataset": r"dataset id",
    "--model": r"^directory written by persim train",
    "--out": r"director",                          # a folder, in every command
    "--device": r"cpu, cuda or cuda:N",
    "--seed": r"seed",
    "--units": r"unit",
    "--episodes": r"episodes per unit",
    "--steps": r"env steps of training",           # persim train's gradient steps: --gradient-steps
    "--force": r"^replace an existing|^replace a (simulator|policy) already in --out",
    "--resume": r"^continue",
    "--tensorboard": r"TensorBoard log",
    "--backend": r"^serial \(this process\) or ray",
    "--address": r"^Ray cluster to join",
    "--bf16": r"bfloat16",
    "--uncertainty-penalty": r"minus this x the members' disagreement|subtract this x disagreement",
    "--policy": r"^random, pure, pure-eps20 or pure-eps40",   # a dataset's behaviour policy only
    "--json": r"^write the results to this JSON file",
    "--params": r"an agent that contributed no data",
}
#: old spellings, still accepted with a warning: (command, argv) -> the destination they fill
DEPRECATED = [
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--dataset-id", "a/b-v0"],
     "dataset", "a/b-v0", "--dataset-id is deprecated, use --dataset"),
    (["data", "info", "a/b-v0"], "dataset_id", "a/b-v0", None),
    (["eval", "predict", "--model", "m", "--horizon", "7"], "scored_steps", 7,
     "--horizon is deprecated, use --scored-steps"),
    (["eval", "reward", "--model", "m", "--policy", "p.zip"], "policy_file", "p.zip",
     "--policy is deprecated, use --policy-file"),
    (["train", "--dataset", "d", "--out", "o", "--steps", "9"], "steps", 9,
     "--steps is deprecated, use --gradient-steps"),
    (["policy", "train", "--model", "m", "--unit", "3", "--steps", "8", "--out", "o"], "units", [3],
     "--unit is deprecated, use --units"),
]


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))


def _shown(parser: argparse.ArgumentParser):
    return [a for a in parser._actions if a.help is not argparse.SUPPRESS
            and not isinstance(a, (argparse._SubParsersAction, argparse._HelpAction,
                                   argparse._VersionAction))]


def test_every_flag_in_several_commands_means_one_thing():
    seen: dict[str, dict[str, str]] = {}
    commands = list(_commands(build_parser()))
    assert len(commands) >= 15
    for path, parser in commands:
        help_text = parser.format_help()          # renders: every help string is well-formed
        assert help_text.startswith("usage: persim")
        for action in _shown(parser):
            assert action.option_strings, f"persim {' '.join(path)}: positional {action.dest!r}; " \
                                          f"inputs are named flags"
            for flag in action.option_strings:
                seen.setdefault(flag, {})[" ".join(path) or "persim"] = action.help or ""
    shared = {flag: uses for flag, uses in seen.items() if len(uses) > 1}
    assert set(shared) <= set(VOCABULARY), f"flags in several commands without a vocabulary entry: " \
                                           f"{sorted(set(shared) - set(VOCABULARY))}"
    for flag, uses in shared.items():
        for command, text in uses.items():
            assert re.search(VOCABULARY[flag], text), f"persim {command} {flag}: {text!r}"
    # --horizon is the planning horizon only; the learned env's episode cut is --rollout-horizon
    assert all("planner" in c or "reward" in c for c in seen["--horizon"])
    # every command that reads a model takes --device, except check (which computes nothing)
    assert {c for c in seen["--model"] if c != "check"} <= set(seen["--device"])


def _parser_for(argv: list[str]) -> argparse.ArgumentParser:
    parser = build_parser()
    for token in argv:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or token not in subs[0].choices:
            return parser
        parser = subs[0].choices[token]
    return parser


@pytest.mark.parametrize("argv, dest, value, warning", DEPRECATED,
                         ids=[" ".join(a[:3]) for a, *_ in DEPRECATED])
def test_old_spellings_still_work_warn_and_are_hidden(argv, dest, value, warning, capsys):
    assert getattr(build_parser().parse_args(argv), dest) == value
    if warning:
        assert warning in capsys.readouterr().err
        old = warning.split()[0]
        parser = _parser_for(argv)
        assert old not in {o for a in _shown(parser) for o in a.option_strings}
        assert re.search(rf"(^|[\s\[(]){re.escape(old)}([\s\],.;)]|$)", parser.format_help()) is None


def test_an_old_positional_still_works_with_a_warning(capsys):
    from persim_agent.cli import main

    assert main(["data", "info", "no/such-v0"]) == 2
    err = capsys.readouterr().err
    assert "the positional dataset_id is deprecated, use --dataset" in err
    assert main(["data", "info", "--dataset", "a/b-v0", "c/d-v0"]) == 2
    assert "give --dataset once" in capsys.readouterr().err
