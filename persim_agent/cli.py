"""The ``persim`` command: ``persim envs``, and the pipeline's subcommands as they land."""

from __future__ import annotations

import argparse
import dataclasses
import errno
import math
import os
import re
import signal
import sys
import threading
import warnings
from collections.abc import Sequence
from typing import Any
from pathlib import Path

import persim_gym
from persim_core.files import (TRAINING_LOCK, WriteFailed, check_outside_packages, check_output_name,
                               raise_if_interrupted)
from persim_core.tables import format_return, format_table
from persim_agent.decisions import PLANNERS, RewardSettings
from persim_agent.flags import (DECIMAL, Deprecated, add_fields, ascii_float, ascii_int, flag_name,
                                from_args, warn_deprecated)
from persim_agent.kinds import MODEL_KINDS, load_model
from persim_agent.planning import PLANNER_SETTINGS, planner_settings
from persim_agent.presets import LR_SCHEDULES, ModelPreset


def _int_at_least(low: int, high: int | None = None):
    """An argparse type: an integer >= ``low`` (and <= ``high``), with a message naming what is
    allowed."""
    def parse(text: str) -> int:
        try:
            value = ascii_int(text)
        except ValueError:
            value = None
        if value is None or value < low or (high is not None and value > high):
            allowed = f">= {low}" if high is None else f"in {low}..{high}"
            raise argparse.ArgumentTypeError(f"must be an integer {allowed}, got {text!r:.40}")
        return value
    return parse


POSITIVE, NON_NEGATIVE = _int_at_least(1), _int_at_least(0)


def _fraction(text: str) -> float:
    """An argparse type: a number in (0, 1]."""
    try:
        value = ascii_float(text)
    except ValueError:
        value = math.nan
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1], got {text!r:.40}")
    return value


#: seeds: what numpy, torch and Gymnasium all take, with room for the per-agent offsets added
SEED = _int_at_least(0, 2**32 - 1)
PARAMS_HELP = ("an agent that contributed no data, e.g. gravity=0.004 (repeatable; its factor comes "
               "from the model's latent.pt, see `persim latent fit`)")


DEVICE_HELP = "cpu, cuda or cuda:N (default cpu)"
#: persim train's flags generated from ModelPreset's fields (its --gradient-steps is the field steps)
TRAIN_FIELDS = ["rank", "epochs", "ensemble", "batch_size", "lr", "lr_schedule", "val_fraction", "patience",
                "loss_steps", "val_steps", "snapshots"]
SEED_HELP = "random seed (default 0)"
ENV_HELP = "environment id, e.g. HeteroCartPole-v0 (`persim envs` lists them)"
DATASET_HELP = "Minari dataset id, e.g. persim/cartpole/random-v0 (`persim data list`)"


def _renamed_positional(args: argparse.Namespace, old: str, flag: str, new: str):
    """The value of ``flag`` (destination ``new``), or of the deprecated positional ``old`` with a
    warning; one of them is required, not both."""
    value, legacy = getattr(args, new), getattr(args, old)
    if legacy and value:
        raise ValueError(f"give {flag} once (the positional spelling is deprecated), not both")
    if legacy:
        warn_deprecated(f"the positional {old}", flag)
        return legacy
    if not value:
        raise ValueError(f"{flag} is required")
    return value


def _device(text: str) -> str:
    """An argparse type: a torch device this machine has, ``cpu`` or ``cuda[:N]``."""
    from persim_agent.simulator import check_device

    try:
        check_device(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


#: the largest unit id a command line may name, and how many it may name (ranges are checked
#: before they are expanded)
MAX_UNIT, MAX_UNITS_NAMED = 10**7 - 1, 10**6


_UNIT_PART = re.compile(r"([0-9]+)(?:-([0-9]+))?", re.ASCII)


def _units_list(text: str) -> list[int]:
    """``"0,3,4"`` -> [0, 3, 4], ``"10-12,20"`` -> [10, 11, 12, 20] for ``--units``: ASCII digits,
    ranges low-high, each unit once."""
    allowed = "comma-separated unit ids >= 0 or ranges such as 0,3,4 or 10-19, each unit once"
    units: list[int] = []
    for part in text.split(","):
        match = _UNIT_PART.fullmatch(part.strip())
        if not match:
            raise argparse.ArgumentTypeError(f"must be {allowed}; {part[:40]!r} is not an id or a range")
        digits = max(len(match[1]), len(match[2] or ""))
        if digits > len(str(MAX_UNIT)) or int(match[2] or match[1]) > MAX_UNIT:
            raise argparse.ArgumentTypeError(f"unit ids go up to {MAX_UNIT:,}, got {part[:40]!r}")
        low, high = int(match[1]), int(match[2] or match[1])
        if high < low:
            raise argparse.ArgumentTypeError(f"must be {allowed}; the range {part[:40]!r} runs high to low")
        if len(units) + high - low + 1 > MAX_UNITS_NAMED:
            raise argparse.ArgumentTypeError(f"names more than {MAX_UNITS_NAMED:,} unit ids, "
                                             f"got {text[:40]!r}{'...' if len(text) > 40 else ''}")
        units += range(low, high + 1)
    if len(set(units)) < len(units):
        seen: set[int] = set()
        twice = next(u for u in units if u in seen or seen.add(u))
        raise argparse.ArgumentTypeError(f"must be {allowed}; unit {twice} is named twice in {text[:60]!r}")
    return units


def _cmd_envs(args: argparse.Namespace) -> int:
    rows = []
    for fam in persim_gym.families():
        for p in fam.params:
            rows.append([fam.env_id, p.name, p.default, p.train_range_str() if p.varied else "fixed",
                         p.valid_range_str(), p.doc])
    print(format_table(["environment", "parameter", "default", "training range", "valid range",
                        "meaning"], rows))
    return 0


def _cmd_behaviour_train(args: argparse.Namespace) -> int:
    from persim_gym import policies

    fam = persim_gym.family(args.env)
    out = args.out or os.environ.get("PERSIM_POLICY_DIR")
    if not out:
        raise ValueError("give --out DIR for the trained policies (then PERSIM_POLICY_DIR=DIR makes "
                         "persim use them; the shipped ones stay as they are)")
    _check_writable("--out" if args.out else "$PERSIM_POLICY_DIR", Path(out))
    known = [str(i) for i in range(len(fam.policy_training_agents))] + ["test"]
    which = args.which or known
    if twice := sorted({w for w in which if which.count(w) > 1}):   # it would train twice in a row
        raise ValueError(f"--which {twice[0]} is given {which.count(twice[0])} times; give each policy once")
    bad = [w for w in which if w not in known]
    if bad:
        raise ValueError(f"--which {bad[0]!r}: not a policy of {fam.env_id}; give agent indices "
                         f"0..{len(known) - 2} and/or 'test'")
    from persim_core.files import exclusive_lock

    which = [int(w) if w.isdigit() else w for w in which]
    _not_a_policy_card("--init", args.init)
    targets = {w: policies.policy_path(fam.env_id, w, out) for w in which}
    for folder in {t.parent for t in targets.values()}:
        if folder.is_symlink():   # the policies would be written where the link points
            raise ValueError(f"{folder} is a symbolic link; persim writes its policies only in folders it "
                             f"made, so remove the link")
    for target in targets.values():
        _check_no_model_in(str(out), target, "--out" if args.out else "$PERSIM_POLICY_DIR", Path(out))
    preset = policies.PRESETS[fam.env_id]   # steps that would train nothing: refused before --out is made
    with warnings.catch_warnings():        # (its rollout warning comes with the training, after the checks)
        warnings.simplefilter("ignore")
        policies.check_sb3_steps(preset.algo, preset.kwargs, 1, args.steps or preset.max_steps,
                                 settable=False)
    with exclusive_lock(Path(out) / TRAINING_LOCK, f"--out {out} (a training writing there)"):
        # a policy or a file at its card's name; an interrupted one (its checkpoint, no policy yet) resumes
        held = [p for t in targets.values() for p in (t, t.with_suffix(".json")) if p.is_file()]
        if held and not args.force:
            raise FileExistsError(f"--out {out} already holds the policy {held[0]}; pass --force to "
                                  f"replace it")
        for w, target in targets.items():
            card = policies.train_policy(fam.env_id, w, seed=args.seed, max_steps=args.steps,
                                         init=args.init, out=target)
            print(format_table(["policy", "agent", "algo", "steps", "train s", "return (20 ep)"],
                               [[card.which, card.agent, card.algo, card.steps, card.train_seconds,
                                 f"{card.return_mean:.1f} ± {card.return_std:.1f}"]]))
    return 0


def _cmd_behaviour_list(args: argparse.Namespace) -> int:
    from persim_gym import policies

    rows = []
    dirs = dict.fromkeys([policies.policy_dir(), policies.SHIPPED_POLICIES])
    for card_path in sorted(p for d in dirs for p in d.glob("*/*.json")
                            if not p.name.endswith(".ckpt.json")):
        c = policies.read_card(card_path)
        init = Path(c["init"]).stem if c.get("init") else "-"
        rows.append([c["env_id"], c["which"], c["agent"], c["algo"], c["steps"], init,
                     c["train_seconds"], f"{c['return_mean']:.1f} ± {c['return_std']:.1f}", c["target"]])
    print(format_table(["environment", "policy", "agent", "algo", "steps", "fine-tuned from",
                        "train s", "return (20 ep)", "target"], rows))
    return 0


def _cmd_data_build(args: argparse.Namespace) -> int:
    from persim_gym import datasets

    fam = persim_gym.family(args.env)
    if args.agents_file and args.agents is not None:
        raise ValueError("give --agents (a number of sampled units) or --agents-file (the units "
                         "themselves), not both")
    agents = datasets.read_agents_file(args.agents_file, fam) if args.agents_file else args.agents or 500
    ds = datasets.build(fam.env_id, args.policy, agents, seed=args.seed,
                        dataset_id=args.dataset, force=args.force, backend=args.backend,
                        address=args.address)
    print(f"wrote {ds.spec.dataset_id}: {ds.total_episodes} episodes, {ds.total_steps} steps")
    return 0


def _cmd_data_list(args: argparse.Namespace) -> int:
    from persim_gym import datasets

    rows = []
    for k, m in sorted(datasets.local_datasets().items()):
        if not isinstance(m, dict) or "persim" not in m:
            continue
        if not isinstance(m["persim"], dict):
            print(f"persim: warning: dataset {k!r} skipped: its metadata field persim must be a JSON "
                  f"object, got {type(m['persim']).__name__}", file=sys.stderr)
            continue
        rows.append([k, m.get("total_episodes"), m.get("total_steps"), m["persim"].get("policy"),
                     m["persim"].get("seed")])
    print(format_table(["dataset", "episodes", "steps", "policy", "seed"], rows))
    return 0


def _cmd_data_info(args: argparse.Namespace) -> int:
    from persim_gym import datasets

    st = datasets.statistics(_renamed_positional(args, "dataset_id", "--dataset", "dataset"))
    print(format_table(["field", "value"], [[k, v] for k, v in st.items()]))
    return 0


def _cmd_data_card(args: argparse.Namespace) -> int:
    from persim_gym import cards

    _check_names("--out", args.out)   # the value as given is named, not the cards folder below it
    _check_writable("--out", Path(args.out) / "cards")
    cards.check_index_links(Path(args.out))   # before any card is written
    ids = _renamed_positional(args, "dataset_id", "--dataset", "dataset")
    for dataset_id in ids:
        cards.check_cardable(dataset_id)
    written = cards.write_cards(ids, Path(args.out), args.force)
    for path in written:   # after the files: a reader of stdout that leaves early loses none
        print(f"wrote {path}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from persim_agent.api import check_model_place
    from persim_core.files import check_output_name, exclusive_lock
    from persim_gym.datasets import check_outside_datasets_root

    out = Path(args.out)
    _check_names("--out", out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} is a file; give a directory")
    check_outside_datasets_root("--out", out)
    _check_writable("--out", out)
    _check_writable("--tensorboard", args.tensorboard)
    check_output_name(*(out / name for name in _model_files()))   # before the epochs, not at the end
    check_model_place("--out", out)
    made = not out.exists()
    try:
        with exclusive_lock(out / TRAINING_LOCK, f"--out {out} (a training writing there)"):
            return _train_locked(args, out)
    except BaseException:
        if made and out.is_dir() and not any(out.iterdir()):
            out.rmdir()   # a refused run leaves no empty --out behind
        raise


def _train_locked(args: argparse.Namespace, out: Path) -> int:
    """``persim train`` once ``--out`` is held (no second training can write there meanwhile)."""
    from persim_agent.api import TRAINING_CHECKPOINT, train

    if (out / "simulator.pt").exists() and not args.force:
        raise FileExistsError(f"--out {out} already holds a simulator; pass --force to replace it")
    from persim_agent.simulator import LOSSES_NAME

    if ((out / LOSSES_NAME).exists() and not (out / "simulator.pt").exists()
            and not (out / TRAINING_CHECKPOINT).exists() and not args.force):   # a user's own CSV
        raise FileExistsError(f"--out {out} holds a {LOSSES_NAME} but no simulator.pt (not a model's "
                              f"folder, and training would replace it); pass --force to replace it, "
                              f"or choose another directory")
    if (out / TRAINING_CHECKPOINT).exists() and not (args.resume or args.force):
        raise FileExistsError(f"--out {out} holds an interrupted training ({TRAINING_CHECKPOINT}); "
                              f"pass --resume to continue it or --force to start over")
    if (args.backend or args.address) and not args.select_rank:
        raise ValueError("--backend/--address spread --select-rank's fits; one training runs in "
                         "this process")

    sim = train(args.dataset, args.out, kind=args.kind, steps=args.steps, seed=args.seed,
                device=args.device, select_rank=args.select_rank, resume=args.resume,
                backend=args.backend, address=args.address, tensorboard=args.tensorboard,
                **{k: getattr(args, k) for k in TRAIN_FIELDS}, **_widths(args))
    h = sim.history
    kept = (f"best epoch {h.best_epoch + 1} kept, validation MSE (normalised) {h.best_val:.4g}"
            if h.val_loss else "no hold-out, last weights kept")
    shape = (f"rank {sim.preset.rank}" if not sim.context_steps
             else f"context from the last {sim.context_steps} transitions")
    print(f"wrote {args.out}: {sim.kind} simulator of {sim.env_id}, {len(sim.units)} units, "
          f"{shape}, {sim.members} members, {h.epochs} of {h.planned_epochs} "
          f"epochs ({h.steps} gradient steps{', stopped early' if h.stopped_early else ''}) in "
          f"{h.seconds:.0f} s; {kept}")
    return 0


def _not_a_policy_card(flag: str, given: str | None, instead: str = "that zip") -> None:
    """Refuse a policy's JSON card given where its zip belongs (it was taken for a damaged pair)."""
    if given and Path(given).suffix == ".json" and Path(given).with_suffix(".zip").is_file():
        raise ValueError(f"{flag} {given} is the card of the policy {Path(given).with_suffix('.zip')}; "
                         f"give {instead}")


def _widths(args: argparse.Namespace) -> dict[str, tuple[int, ...]]:
    """``--width N``: every hidden layer of the preset's state and action factors N wide (the
    depths kept); nothing without it. It, ``--loss-steps``, ``--val-steps`` and ``--snapshots`` are
    the tensor model's, refused for the CaDM kinds."""
    for flag, value, what in (("--loss-steps", args.loss_steps, "training loss"),
                              ("--val-steps", args.val_steps, "validation error"),
                              ("--snapshots", args.snapshots, "members")):
        if value is not None and args.kind not in ("persim", "pooled"):
            raise ValueError(f"{flag} {value} sets the tensor model's {what} (--kind persim or pooled); "
                             f"--kind {args.kind} trains on CaDM's own loss")
    if args.width is None:
        return {}
    if args.kind not in ("persim", "pooled"):
        raise ValueError(f"--width {args.width} sets the tensor model's factor networks (--kind persim "
                         f"or pooled); --kind {args.kind} has CaDM's networks")
    from persim_agent.presets import preset
    from persim_gym.datasets import load_dataset, persim_metadata

    p = preset(persim_metadata(load_dataset(args.dataset))["env_id"])
    return {"state_hidden": (args.width,) * len(p.state_hidden),
            "action_hidden": (args.width,) * len(p.action_hidden)}


def _parse_params(text: str) -> dict[str, float]:
    """``"force=2,length=0.3"`` -> dict; a clear error names the argument."""
    out = {}
    for item in text.split(","):
        name, eq, value = item.partition("=")
        if name.strip() in out:
            raise ValueError(f"--params names {name.strip()!r} twice in {text!r}; give each once")
        # a decimal number in ASCII: Python's float() also takes 1_0, other scripts' digits, inf
        if not eq or not name.strip() or not DECIMAL.fullmatch(value.strip()):
            raise ValueError(f"--params must look like NAME=VALUE[,NAME=VALUE...] with decimal numbers "
                             f"(e.g. force=10,length=0.5), got {text!r}")
        number = float(value)
        if number == 0 and re.search(r"[1-9]", value.split("e")[0].split("E")[0]):
            raise ValueError(f"--params {name.strip()}={value.strip()} is too small for a float (it would "
                             f"be 0); give a value in the parameter's range")
        if not math.isfinite(number):
            raise ValueError(f"--params {name.strip()}={value.strip()} is too large for a float; give a "
                             f"value in the parameter's range")
        out[name.strip()] = number
    return out


def _eval_units(sim, args: argparse.Namespace) -> list[int] | None:
    """Units given by --units, or unseen agents given by --params (factors from latent.pt)."""
    if args.units and args.params:
        raise ValueError("give --units (training units) or --params (unseen agents), not both")
    if args.params:
        from persim_agent.latent import CovariateMap, add_agent

        if sim.kind != "persim":   # the advice to fit a map would then be refused in turn
            raise ValueError(f"--params: a {sim.kind} simulator has no agent factors to map an unseen "
                             f"agent to; use a persim model (persim train --kind persim)")

        agents = [_parse_params(p) for p in args.params]   # bad input before the map is read
        cmap = CovariateMap.load(args.model, sim)
        for p in agents:
            persim_gym.family(sim.env_id).validate(p)   # an unknown name is refused, not warned about
            if ignored := [k for k in p if k not in cmap.covariates]:
                warnings.warn(f"--params {', '.join(f'{k}={p[k]:g}' for k in ignored)}: latent.pt maps "
                              f"{', '.join(cmap.covariates)} only, so the agent's factor ignores "
                              f"{', '.join(ignored)} (the real env uses it)")
        return [add_agent(sim, p, cmap(p)) for p in agents]
    return args.units


def _cmd_check(args: argparse.Namespace) -> int:
    from persim_agent.simulator import CheckpointError

    try:
        sim, repaired = load_model(args.model), False
    except CheckpointError:
        if not args.repair:
            raise
        from persim_core.files import exclusive_lock

        model = Path(args.model)                    # the new summary goes beside the weights
        folder = model if model.is_dir() else model.parent
        _check_writable("--model", folder)
        with exclusive_lock(folder / TRAINING_LOCK, f"--model {args.model} (a training writing there)"):
            sim, repaired = load_model(args.model, repair=True), True
    kept = sim.replaced_summary
    print(f"{args.model}: {sim.kind} simulator of {sim.env_id}, {len(sim.units)} units; "
          + ("simulator.pt and simulator.json agree" if not repaired else
             "simulator.json written from simulator.pt, " + (f"the old one kept as {kept.name}" if kept
                                                             else "where there was none")))
    return 0


def _cmd_latent_fit(args: argparse.Namespace) -> int:
    from persim_agent import latent
    from persim_agent.simulator import PersonalizedSimulator

    from persim_core.files import exclusive_lock

    sim = PersonalizedSimulator.load(args.model, device=args.device)
    file = latent.latent_file(args.model)            # beside the weights
    _check_writable("--model", file.parent)
    with exclusive_lock(file.parent / TRAINING_LOCK, f"--model {args.model} (a training writing there)"):
        if file.exists() and not file.is_file():   # --force replaces a map, never a folder or FIFO
            raise ValueError(f"{file} is not a regular file (a directory, FIFO or device), so not a "
                             f"covariate map --force may replace; remove it, then fit again")
        if file.exists() and not args.force:
            raise FileExistsError(f"--model {args.model} already holds a covariate map ({file.name}); "
                                  f"pass --force to replace it")
        return _fit_latent_locked(args, sim, file)


def _fit_latent_locked(args: argparse.Namespace, sim, file: Path) -> int:
    """``persim latent fit`` once the model's folder is held."""
    from persim_agent import latent

    cmap = latent.fit_covariate_map(sim, fraction=args.fraction, seed=args.seed)
    factors = latent.unit_factors(sim)
    held = [i for i in range(len(sim.units)) if i not in set(cmap.train_units)] or cmap.train_units
    err = sum(float((cmap(sim.units[i]) - factors[:, i]).pow(2).mean()) for i in held) / len(held)
    print(f"wrote {cmap.save(file)}: covariates {', '.join(cmap.covariates)} -> agent factors, "
          f"fitted on {len(cmap.train_units)} of {len(sim.units)} units; factor MSE on "
          f"{'the other' if len(held) < len(sim.units) else 'all'} {len(held)} units {err:.3g} "
          f"(factor variance {float(factors.var()):.3g})")
    return 0


def _cmd_eval_predict(args: argparse.Namespace) -> int:
    from persim_agent import evaluation, experiment
    from persim_core.files import figure_writer, json_text, write_together

    _check_writable("--json", args.json, directory=False)
    if args.plot is not None and args.plot.endswith(os.sep) and not Path(args.plot).is_dir():
        raise ValueError(f"--plot {args.plot}: no such folder; create it, or give a file name ending in .png")
    if args.plot is not None and Path(args.plot).is_dir():
        args.plot = str(Path(args.plot) / "prediction.png")   # --plot DIR: the file it writes there
    _check_writable("--plot", args.plot, directory=False, parent_must_exist=True)
    sim = load_model(args.model, device=args.device)
    if args.plot is None:   # the default, beside the model just found
        model = Path(args.model)            # the folder, or its simulator.pt
        folder = model.resolve() if model.is_dir() else model.resolve().parent   # "M/x/.." is M
        args.plot = str(folder / "prediction.png")
        _check_writable("--plot", args.plot, directory=False)
    proto = evaluation.protocol(args.protocol, sim.env_id, args.test_epsilon, args.scored_steps)
    units = _eval_units(sim, args)
    res = evaluation.evaluate_prediction(sim, units, episodes=args.episodes, seed=args.seed,
                                         protocol_=proto, backend=args.backend, address=args.address)
    policy = evaluation.dataset_policy_of(sim)
    rows = []
    for r in res:
        ref = evaluation.paper_prediction(sim.env_id, policy, r.params, sim.kind)
        rows.append([r.unit, ", ".join(f"{k}={v:g}" for k, v in r.params.items()), f"{r.rmse:.4f}",
                     f"{r.r2_median:.3f}", r.episodes, f"{ref['rmse']:.3f}" if ref else "-",
                     f"{ref['r2']:.3f}" if ref else "-"])
    files = {}   # the files first, renamed together: a reader of stdout that leaves early loses no work
    if args.json:
        files[args.json] = json_text({
            "env_id": sim.env_id, "model": str(args.model), "kind": sim.kind,
            "dataset_id": sim.dataset_id, "protocol": dataclasses.asdict(proto),
            "episodes": args.episodes, "seed": args.seed,
            "units": [{"unit": r.unit, "params": r.params, **experiment.prediction_record(r)}
                      for r in res]})
    if args.plot and res:
        files[args.plot] = figure_writer(evaluation.prediction_figure(res[:2], sim.env_id))
    write_together(files)
    print(f"{sim.env_id}, {sim.kind} model {args.model}, protocol {proto.name} (test epsilon "
          f"{proto.test_epsilon:g}, warm-up {proto.warmup}, {proto.horizon} scored steps), "
          f"{args.episodes} episodes per unit")
    print(format_table(["unit", "params", "RMSE", "median R2", "episodes scored", "paper RMSE",
                        "paper R2"], rows))
    if args.plot and res:
        print(f"wrote {args.plot}")
    return 0


def _hyperparameter(text: str) -> tuple[str, object]:
    """``--set key=value`` -> (key, value), the value read as JSON where it parses (numbers, lists,
    dicts, true/false/null; a key twice in one object refused, as in every file), else kept as a
    string."""
    import json

    from persim_core.files import parse_json

    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"must be NAME=VALUE such as learning_rate=3e-4, got {text!r}")
    try:
        return key, parse_json(value.encode("utf-8", "surrogateescape"), f"--set {key}")
    except (json.JSONDecodeError, UnicodeError):
        return key, value
    except ValueError as e:   # a key twice, a nesting too deep
        raise argparse.ArgumentTypeError(str(e)) from None


def _cmd_policy_train(args: argparse.Namespace) -> int:
    from persim_agent.policy_training import check_checkpoint, recipe_for, train_in_simulator
    from persim_gym.datasets import check_outside_datasets_root

    if Path(args.out).suffix == ".zip":
        warn_deprecated("--out FILE.zip", "--out DIR (DIR/policy.zip)")
        out = Path(args.out)
    else:
        _check_writable("--out", args.out)
        out = Path(args.out) / "policy.zip"
    _check_writable("--out", str(out), directory=False,
                    names=[out.name, *(out.with_suffix(x).name for x in (".json", ".ckpt.pt", ".ckpt.json"))])
    check_outside_datasets_root("--out", out.parent)
    _check_no_model_in(args.out, out)
    if out.with_suffix(".md").exists():   # X.json beside X.md is a dataset card's name: never replaced
        raise ValueError(f"--out {args.out}: the policy's card {out.with_suffix('.json')} would take the "
                         f"name of the dataset card beside {out.with_suffix('.md')}; give another name")
    _check_writable("--tensorboard", args.tensorboard)
    options = {"start": args.start, "horizon": args.rollout_horizon,
               "max_disagreement": args.max_disagreement,
               "uncertainty_penalty": args.uncertainty_penalty, "bf16": args.bf16 or None,
               "halt_penalty": args.halt_penalty, "shaping": args.shaping,
               "standardise": args.standardise, "device": None if args.device == "cpu" else args.device}
    options = {k: v for k, v in options.items() if v is not None}
    if args.units is None:
        raise ValueError("--units is required: one unit (a policy for that agent) or several")
    units = args.units[0] if len(args.units) == 1 else args.units
    names = [k for k, _ in args.set or []]
    if twice := sorted({k for k in names if names.count(k) > 1}):   # the later one would win silently
        raise ValueError(f"--set {twice[0]} is given {names.count(twice[0])} times; give each setting once")
    common = dict(recipe=args.recipe, n_envs=args.n_envs, hyperparameters=dict(args.set or []),
                  agent_features=args.agent_features, seed=args.seed, eval_units=args.eval_units,
                  eval_episodes=args.episodes, progress=True, resume=args.resume,
                  tensorboard=args.tensorboard, **options)
    from persim_core.files import exclusive_lock

    if args.morel_kappa is not None and args.max_disagreement is not None:
        raise ValueError("give --morel-kappa (a threshold relative to the data) or "
                         "--max-disagreement (an absolute one), not both")
    recipe_for(args.recipe, args.algo)   # refused before --out is made
    if args.resume:
        check_checkpoint(out)
    card = out.with_suffix(".json")
    if out.exists() and not args.resume and not args.force:
        raise FileExistsError(f"--out {out.parent} already holds a policy ({out.name}); pass --force to "
                              f"replace it")
    if card.is_file() and not out.exists() and not args.force:   # no policy's card: a report, notes
        raise FileExistsError(f"--out {out.parent} already holds {card.name}, which the policy's card "
                              f"would replace; pass --force to replace it")
    state = out.with_suffix(".ckpt.json")
    if not args.resume and not args.force and (state.exists() or state.with_suffix(".pt").exists()):
        raise FileExistsError(f"--out {out.parent} holds an interrupted policy training "
                              f"({state.with_suffix('.pt').name}); pass --resume to continue it or "
                              f"--force to start over")
    made = not out.parent.exists()
    try:
        # the lock a model's training takes too: neither writes while the other does
        with exclusive_lock(out.parent / TRAINING_LOCK, f"--out {out} (a training writing there)"):
            _check_no_model_in(args.out, out)   # again: one may have finished meanwhile
            if args.morel_kappa is not None:
                from persim_agent.morel import train_morel

                res = train_morel(args.model, units, args.algo, args.steps, out, args.morel_kappa,
                                  **common)
                m = res["morel"]
                print(f"MOReL: halting above {m['threshold']:.4g} = {m['kappa']:g} x the largest "
                      f"disagreement on the {m['data_transitions']} dataset transitions "
                      f"({m['data_disagreement']:.4g})")
            else:
                res = train_in_simulator(args.model, units, args.algo, args.steps, out, **common)
    except BaseException as e:
        if made and out.parent.is_dir() and not any(out.parent.iterdir()):
            out.parent.rmdir()   # a refused run leaves no empty --out behind
        if isinstance(e, KeyboardInterrupt) and not str(e) and state.is_file():   # say how to go on
            raise KeyboardInterrupt(f"policy training interrupted; its last checkpoint is saved in "
                                    f"{state.with_suffix('.pt')}: run the same command with "
                                    f"--resume") from None
        raise
    print(f"wrote {out}: {res['algo']} ({res['recipe']}, {res['n_envs']} envs) trained "
          f"{res['num_timesteps']} simulated steps, {res['gradient_updates']} updates, inside the "
          f"learned simulator of units {_span(res['units'])} in {res['train_seconds']} s; "
          f"{res['ms_per_action']} ms per action")
    print(f"return on the real {res['env_id']} over {args.episodes} episodes:")
    print(format_table(["unit", "params", "return"],
                       [[r["unit"], ", ".join(f"{k}={v:g}" for k, v in r["params"].items()),
                         format_return(r["mean_return"], r["std_return"], r["episodes"])]
                        for r in res["results"]]))
    return 0


def _check_no_model_in(flag_value: str, out: Path, flag: str = "--out", locked: Path | None = None) -> None:
    """Refuse a policy file ``out`` in a folder holding a simulator, or one level below it (its
    files could replace the model's, and ``persim train --force`` there refuses a folder holding
    a policy): the advice names a folder beside the model's. An interrupted training's checkpoint
    counts, and so does a training running one folder up (``locked``, default ``out``'s folder, is
    the folder whose lock the command takes itself: a training there is refused by that lock)."""
    from persim_agent.api import TRAINING_CHECKPOINT
    from persim_agent.simulator import CHECKPOINT_NAME

    for model in (out.parent, out.parent.parent):   # a card simulator.json for simulator.zip, ...
        held = next((n for n in (CHECKPOINT_NAME, TRAINING_CHECKPOINT) if (model / n).exists()), None)
        if held is None and model != (locked or out.parent) and _training_there(model):
            held = "a training writing there now"
        if held:
            raise ValueError(f"{flag} {flag_value}: {model} holds a simulator ({held}); a "
                             f"policy's files {'there' if model == out.parent else 'below it'} could "
                             f"replace the model's or stop its retraining, so give a directory of its "
                             f"own (e.g. {_beside(model, Path(flag_value))})")


def _training_there(folder: Path) -> bool:
    """Whether a training holds ``folder``'s training lock now (a lock file left by a killed
    process is no training: it is taken and removed)."""
    from persim_core.files import LockedError, exclusive_lock

    if not (folder / TRAINING_LOCK).is_file() or (folder / TRAINING_LOCK).is_symlink():
        return False
    try:
        with exclusive_lock(folder / TRAINING_LOCK, str(folder)):
            return False
    except LockedError:
        return True


def _beside(model: Path, given: Path) -> Path:
    """``given`` (a path in or below the folder ``model``) moved to a folder beside it,
    ``<model>-policy`` (relative to here where ``given`` is)."""
    try:
        rest = given.relative_to(model)
    except ValueError:
        rest = Path(given.name)
    folder = model.absolute().resolve()      # "." has no name of its own
    there = folder.parent / (folder.name + "-policy") / rest
    return there if given.is_absolute() else Path(os.path.relpath(there))


def _span(units: list[int]) -> str:
    """[3] -> '3'; [10, ..., 19] -> '10-19' where contiguous; else comma-separated."""
    if len(units) > 2 and units == list(range(units[0], units[-1] + 1)):
        return f"{units[0]}-{units[-1]}"
    return ",".join(map(str, units))


def _cmd_eval_reward(args: argparse.Namespace) -> int:
    from persim_agent import decisions, evaluation, experiment
    from persim_core.files import write_json_atomic

    _check_writable("--json", args.json, directory=False)
    for flag in ("policy_file", "guide_policy_file"):   # persim policy train --out DIR: its policy.zip
        given = getattr(args, flag)
        if given and Path(given).is_dir():
            setattr(args, flag, str(Path(given) / "policy.zip"))
        _not_a_policy_card(flag_name(flag), getattr(args, flag), "that zip or its folder")
    settings = from_args(decisions.RewardSettings, args)   # checked before the model is read
    names = ["optimizer", *{f.name for cls in PLANNER_SETTINGS.values() for f in dataclasses.fields(cls)}]
    given = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    if given and settings.planner == "sb3":
        raise ValueError(f"{', '.join(flag_name(k) for k in given)}: planner settings; --planner sb3 "
                         f"acts with its policy and would ignore them")
    sim = load_model(args.model, device=args.device)
    if settings.planner != "sb3":
        plan = planner_settings(sim.num_actions is not None, **given)
        settings = dataclasses.replace(settings, plan=plan)
    settings = settings.for_model(sim)
    units = _eval_units(sim, args)
    res = decisions.evaluate_reward(sim, settings, units, backend=args.backend, address=args.address)
    policy = evaluation.dataset_policy_of(sim)
    rows = []
    for r in res:
        persim, true_mpc = decisions.paper_reward(sim.env_id, policy, r.params, sim.kind)
        rows.append([r.unit, ", ".join(f"{k}={v:g}" for k, v in r.params.items()),
                     format_return(r.mean, r.std, len(r.returns)), f"{1000 * r.seconds_per_action:.1f}",
                     f"{persim['mean']:g} ± {persim['std']:g}" if persim else "-",
                     f"{true_mpc['mean']:g} ± {true_mpc['std']:g}" if true_mpc else "-"])
    if args.json:   # before the table: a reader of stdout that leaves early loses no work
        write_json_atomic(args.json, {
            "env_id": sim.env_id, "model": str(args.model), "settings": settings.record(),
            "training": sim.training_summary(), "preset": sim.preset.record(),
            "units": [{**experiment.reward_record(r), "returns": r.returns} for r in res]})
    print(f"{sim.env_id}, planner {settings.planner}, model {args.model}, {settings.episodes} episodes "
          f"per unit" + (f", {settings.lockstep} in lockstep (ms/action: the batch's time per decision)"
                         if settings.lockstep > 1 else ""))
    from persim_core.paper import METHODS
    print(format_table(["unit", "params", "return", "ms/action", f"paper {METHODS.get(sim.kind, sim.kind)}",
                        "paper true env + MPC"],
                       rows))
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from persim_agent.reproduce import default_out, reproduce
    from persim_core.files import exclusive_lock

    env = _renamed_positional(args, "env_id", "--env", "env")
    out = Path(args.out) if args.out else default_out(env, "full" if args.full else "quick")
    _check_writable("--out" if args.out else "--out (default)", out)   # the default checked as given
    with exclusive_lock(out / TRAINING_LOCK, f"--out {out} (a reproduction writing there)"):
        report = reproduce(env, "full" if args.full else "quick", out, seed=args.seed,
                           backend=args.backend, address=args.address)
    print(report.read_text().split("![")[0])
    print(f"wrote {report} and {report.with_suffix('.html')}")
    return 0


def _add_backend(p: argparse.ArgumentParser) -> None:
    from persim_core.backend import BACKENDS

    p.add_argument("--backend", choices=BACKENDS, help="serial (this process) or ray (tasks on a Ray "
                   "cluster; same results; needs persim[ray]); default $PERSIM_BACKEND or serial")
    p.add_argument("--address", help="Ray cluster to join, e.g. HEAD:6379 or auto (default "
                   "$PERSIM_RAY_ADDRESS, else with --backend ray a local cluster on this machine's cores)")


THREADS_HELP = ("torch CPU threads (default $PERSIM_THREADS, else 1: the models here are small, and "
                "torch's one thread per core spins against other load; HalfCheetah training on an idle "
                "machine gains from 2)")


def _with_threads(add_parser):
    """``add_parser`` of a subparsers action, giving each new parser ``--threads`` (unset unless given,
    so that the deepest one given wins) and the same treatment for its own subcommands."""
    def add(*a, **kw):
        p = add_parser(*a, **kw)
        p.add_argument("--threads", type=POSITIVE, default=argparse.SUPPRESS, help=THREADS_HELP)
        subparsers = p.add_subparsers

        def add_subparsers(**skw):
            action = subparsers(**skw)
            action.add_parser = _with_threads(action.add_parser)
            return action
        p.add_subparsers = add_subparsers
        return p
    return add


class _Parser(argparse.ArgumentParser):
    """argparse whose errors follow the rule of every other bad input: one line naming the flag,
    the value and what is allowed, exit 2 (the usage block is one ``--help`` away); a path flag
    given as an empty string is refused (it would mean the current directory)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def parse_known_args(self, args=None, namespace=None):
        ns, rest = super().parse_known_args(args, namespace)
        for name in PATH_FLAGS:
            if isinstance(v := getattr(ns, name, None), str) and not v.strip():
                self.error(f"argument --{name.replace('_', '-')}: give a path, not an empty string")
        return ns, rest


#: the flags that name a file or folder
PATH_FLAGS = ("out", "model", "json", "plot", "agents_file", "policy_file", "guide_policy_file", "init",
              "tensorboard")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="persim", description=__doc__)
    parser.add_argument("--version", action="version", version=f"persim {persim_gym.__version__}")
    parser.add_argument("--threads", type=POSITIVE, help=THREADS_HELP)
    sub = parser.add_subparsers(dest="command", required=True)
    # every subcommand takes --threads too (persim train --threads 2 ...), the last one given wins
    sub.add_parser = _with_threads(sub.add_parser)
    envs = sub.add_parser("envs", help="list the environments, their parameters and ranges")
    envs.set_defaults(func=_cmd_envs)

    rep = sub.add_parser("reproduce", help="the whole pipeline for one environment, with a report")
    rep.add_argument("--env", help=ENV_HELP)
    rep.add_argument("env_id", nargs="?", help=argparse.SUPPRESS)   # deprecated spelling of --env
    mode = rep.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="a CPU budget of minutes (default)")
    mode.add_argument("--full", action="store_true", help="the paper's protocol: 4 datasets, 300 "
                      "epochs, returns over 5 x 20 episodes (hours on CPU; spread it with --backend ray)")
    rep.add_argument("--out", help="output directory (default runs/reproduce-<env>-<mode>)")
    rep.add_argument("--seed", type=SEED, default=0, help=SEED_HELP)
    _add_backend(rep)
    rep.set_defaults(func=_cmd_reproduce)

    pol = sub.add_parser("behaviour", help="the behaviour (logging) and test policies, trained on "
                         "real envs").add_subparsers(dest="behaviour_command", required=True)
    train = pol.add_parser("train", help="train logging policies (SB3) on the policy-training agents")
    train.add_argument("--env", required=True, help=ENV_HELP)
    train.add_argument("--which", nargs="*", help="policy-training agent indices and/or 'test' "
                       "(default: all of them and the test policy)")
    train.add_argument("--steps", type=POSITIVE, help="env steps of training (default: the preset's)")
    train.add_argument("--seed", type=SEED, default=0, help=SEED_HELP)
    train.add_argument("--init", help="start from this saved policy (fine-tuning)")
    train.add_argument("--out", help="directory for the policies (default $PERSIM_POLICY_DIR; the "
                       "shipped ones in the package are never written)")
    train.add_argument("--force", action="store_true", help="replace a policy already in --out (any of "
                       "--which)")
    train.set_defaults(func=_cmd_behaviour_train)
    lst = pol.add_parser("list", help="the trained policies and their cards")
    lst.set_defaults(func=_cmd_behaviour_list)

    data = sub.add_parser("data", help="the offline datasets (Minari)").add_subparsers(
        dest="data_command", required=True)
    b = data.add_parser("build", help="collect one trajectory per agent into a Minari dataset")
    b.add_argument("--env", required=True, help=ENV_HELP)
    b.add_argument("--policy", required=True, help="random, pure, pure-eps20 or pure-eps40")
    b.add_argument("--agents", type=POSITIVE,
                   help="number of units; units 0-4 are the test agents (default 500)")
    b.add_argument("--agents-file", help="JSON list of parameter dicts, the whole population in "
                   "unit order; parameters (training range): " + "; ".join(
                       f"{f.env_id}: " + ", ".join(f"{p.name} {p.train_range_str()}" for p in f.params
                                                   if p.varied) for f in persim_gym.families()))
    b.add_argument("--seed", type=SEED, default=0, help=SEED_HELP)
    b.add_argument("--dataset", help="dataset id to write (default persim/<env>/<policy>-v0)")
    b.add_argument("--dataset-id", action=Deprecated, new="--dataset", dest="dataset")
    b.add_argument("--force", action="store_true", help="replace an existing dataset")
    _add_backend(b)
    b.set_defaults(func=_cmd_data_build)
    data.add_parser("list", help="local persim datasets").set_defaults(func=_cmd_data_list)
    i = data.add_parser("info", help="units, episodes, transitions, return/length statistics")
    i.add_argument("--dataset", help=DATASET_HELP)
    i.add_argument("dataset_id", nargs="?", help=argparse.SUPPRESS)   # deprecated spelling of --dataset
    i.set_defaults(func=_cmd_data_info)
    c = data.add_parser("card", help="write datasets/cards/<id>.md and refresh datasets/README.md")
    c.add_argument("--dataset", nargs="+", help="Minari dataset ids, e.g. persim/cartpole/random-v0")
    c.add_argument("dataset_id", nargs="*", help=argparse.SUPPRESS)   # deprecated spelling of --dataset
    c.add_argument("--out", default="datasets", help="directory of the cards and README.md "
                   "(default ./datasets, the repository's)")
    c.add_argument("--force", action="store_true", help="replace an existing card that records other "
                   "arrays (a rebuilt or damaged dataset); the old card is kept beside it as "
                   ".replaced-<time>")
    c.set_defaults(func=_cmd_data_card)

    t = sub.add_parser("train", help="train a personalized simulator (ensemble) on a dataset")
    t.add_argument("--dataset", required=True, help=DATASET_HELP)
    t.add_argument("--out", required=True, help="output directory (simulator.pt is written there)")
    t.add_argument("--kind", choices=list(MODEL_KINDS), default="persim",
                   help="persim: tensor model with agent factors; pooled: same networks, no agent factor; "
                   "cadm / cadm-pets: the paper's CaDM baselines, the agent inferred from its last 10 "
                   "transitions (Vanilla: one model; PE-TS: 5 probabilistic members; default 5,000 "
                   "steps of batch 256) (elsewhere --model names a trained model's directory)")
    t.add_argument("--steps", type=POSITIVE, action=Deprecated, new="--gradient-steps", dest="steps")
    t.add_argument("--gradient-steps", type=POSITIVE, dest="steps", help="train at least this many "
                   "gradient steps (default: "
                   "the preset's, 30,000-40,000, so that small datasets are not under-trained)")
    add_fields(t, [ModelPreset], only=TRAIN_FIELDS, defaults="the environment's preset, persim_agent.PRESETS",
               types_={"rank": POSITIVE, "epochs": POSITIVE, "ensemble": POSITIVE, "batch_size": POSITIVE,
                       "patience": NON_NEGATIVE, "loss_steps": POSITIVE, "val_steps": POSITIVE,
                       "snapshots": POSITIVE},
               choices={"lr_schedule": LR_SCHEDULES})
    t.add_argument("--width", type=_int_at_least(1, 65536), help="units in every hidden layer of the "
                   "state and action factors, their depths kept (default the preset's widths, the paper's)")
    t.add_argument("--seed", type=SEED, default=0, help=SEED_HELP)
    t.add_argument("--device", type=_device, default="cpu", help=DEVICE_HELP)
    t.add_argument("--force", action="store_true", help="replace a simulator already in --out")
    t.add_argument("--resume", action="store_true", help="continue a training that was interrupted "
                   "(Ctrl-C, SIGTERM or a crash) from --out's training-checkpoint.pt, with the same "
                   "arguments; the result equals an uninterrupted run's")
    t.add_argument("--select-rank", action="store_true",
                   help="choose r by validation error over {3, 5, 10, 15, 20, 30} (one fit per "
                   "rank: tasks on --backend)")
    t.add_argument("--tensorboard", metavar="DIR", help="write a TensorBoard log of each epoch's "
                   "losses and learning rate under DIR (SB3's logger; needs `pip install "
                   "persim[tensorboard]`)")
    _add_backend(t)
    t.set_defaults(func=_cmd_train)
    ck = sub.add_parser("check", help="check a trained simulator: simulator.pt loads and "
                        "simulator.json agrees with it field by field")
    ck.add_argument("--model", required=True, help="directory written by persim train")
    ck.add_argument("--repair", action="store_true", help="where they disagree, keep the weights: "
                    "keep the old simulator.json as simulator.json.replaced-<time> and write it anew")
    ck.set_defaults(func=_cmd_check)

    ev = sub.add_parser("eval", help="evaluate a simulator").add_subparsers(
        dest="eval_command", required=True)
    pr = ev.add_parser("predict", help="long-horizon prediction error (appendix F.1)")
    pr.add_argument("--model", required=True, help="directory written by persim train")
    pr.add_argument("--units", type=_units_list,
                    help="comma-separated unit ids (default: 0,1,2,3,4, the test agents)")
    pr.add_argument("--params", action="append", help=PARAMS_HELP)
    pr.add_argument("--protocol", choices=["paper", "clean"], default="paper",
                    help="paper: as the published code measured (its DQN test policies acted at "
                    "random 90%% of the time; 51 scored steps from step 10); clean: the test policy "
                    "as trained, 50 steps from step 10 (default paper)")
    pr.add_argument("--test-epsilon", type=ascii_float, help="probability that a test action is replaced "
                    "by a uniform random one (default: the protocol's)")
    pr.add_argument("--episodes", type=POSITIVE, default=200, help="episodes per unit scored (default 200)")
    pr.add_argument("--scored-steps", type=POSITIVE, help="steps scored per episode (default: the "
                    "protocol's, 51 or 50)")
    pr.add_argument("--horizon", type=POSITIVE, action=Deprecated, new="--scored-steps", dest="scored_steps")
    pr.add_argument("--seed", type=SEED, default=0, help=SEED_HELP)
    pr.add_argument("--device", type=_device, default="cpu", help=DEVICE_HELP)
    pr.add_argument("--json", help="write the results to this JSON file")
    pr.add_argument("--plot", help="PNG of predicted vs true trajectories for the first two units "
                    "(default: <model>/prediction.png; a directory: prediction.png in it; its "
                    "directory must exist)")
    _add_backend(pr)
    pr.set_defaults(func=_cmd_eval_predict)
    rw = ev.add_parser("reward", help="return on the real env (appendix Tables 9-11)")
    rw.add_argument("--model", required=True, help="directory written by persim train")
    add_fields(rw, [RewardSettings], only=["planner"], choices={"planner": PLANNERS})
    add_fields(rw, [RewardSettings], only=["policy_file", "trust_policy_file", "guide_policy_file"])
    rw.add_argument("--policy", action=Deprecated, new="--policy-file", dest="policy_file")
    rw.add_argument("--units", type=_units_list, help="comma-separated unit ids (default: 0,1,2,3,4)")
    rw.add_argument("--params", action="append", help=PARAMS_HELP)
    add_fields(rw, [RewardSettings], only=["episodes", "seed"],
               types_={"episodes": POSITIVE, "seed": SEED})
    rw.add_argument("--device", type=_device, default="cpu", help=DEVICE_HELP)
    rw.add_argument("--json", help="write the results to this JSON file")
    rw.add_argument("--optimizer", choices=list(PLANNER_SETTINGS), help="the planner: random-shooting "
                    "(discrete actions), the paper's cem (box actions, default) or icem (Pinneri et al. "
                    "2020; ~100 instead of 1,200 sequences per step)")
    add_fields(rw, PLANNER_SETTINGS.values(), types_={
        "candidates": POSITIVE, "horizon": POSITIVE, "elites": POSITIVE, "iterations": NON_NEGATIVE})
    add_fields(rw, [RewardSettings], only=["bf16", "uncertainty_penalty", "lockstep"],
               types_={"lockstep": POSITIVE})
    _add_backend(rw)
    rw.set_defaults(func=_cmd_eval_reward)

    la = sub.add_parser("latent", help="agents that contributed no data (appendix F.5)").add_subparsers(
        dest="latent_command", required=True)
    lf = la.add_parser("fit", help="learn covariates -> agent factors; writes <model>/latent.pt")
    lf.add_argument("--model", required=True, help="directory written by persim train (a persim model)")
    lf.add_argument("--fraction", type=_fraction, default=1.0, help="fraction p of the units whose "
                    "covariates are used (default 1)")
    lf.add_argument("--seed", type=SEED, default=0, help=SEED_HELP)
    lf.add_argument("--force", action="store_true",
                    help="replace an existing covariate map (latent.pt) in --model")
    lf.add_argument("--device", type=_device, default="cpu", help=DEVICE_HELP)
    lf.set_defaults(func=_cmd_latent_fit)

    po = sub.add_parser("policy", help="policies trained inside a learned simulator").add_subparsers(
        dest="policy_command", required=True)
    pt = po.add_parser("train", help="train an SB3 agent only inside the learned simulator")
    pt.add_argument("--model", required=True, help="directory written by persim train")
    pt.add_argument("--units", type=_units_list, help="the units (agents) trained for: "
                    "one (a policy for that agent), or several, e.g. 10-19 or 0,3,4, for one policy "
                    "for all (with --agent-features: conditioned on each agent's learned factor)")
    pt.add_argument("--unit", type=_units_list, action=Deprecated, new="--units", dest="units")
    pt.add_argument("--algo", choices=["ppo", "dqn", "sac", "td3"], help="the algorithm (default: the "
                    "recipe's; alone: SB3's defaults on one env)")
    pt.add_argument("--recipe", help="named settings (persim_agent.policy_training.RECIPES): "
                    "ppo, dqn, sac, td3 (SB3's defaults, one env), ppo-batched (1024 envs), "
                    "sac-batched (32 envs, 8 updates per step), mopo (sac-batched on 5-step "
                    "rollouts from dataset states, penalty 1)")
    pt.add_argument("--set", type=_hyperparameter, action="append", metavar="NAME=VALUE",
                    help="override one SB3 setting of the recipe, e.g. learning_rate=3e-4 or "
                    "'policy_kwargs={\"net_arch\": [64, 64]}' (repeatable)")
    pt.add_argument("--n-envs", type=POSITIVE, help="simulated envs stepped as one batch (default: "
                    "the recipe's)")
    pt.add_argument("--agent-features", action="store_true", help="append the agent's learned factor "
                    "to the observation (one policy for many agents)")
    pt.add_argument("--shaping", type=ascii_float, help="weight of the family's potential-based reward "
                    "shaping while training (MountainCar: height plus speed squared; the optimal "
                    "policy is unchanged; reported returns are the real env's)")
    pt.add_argument("--standardise", action=argparse.BooleanOptionalAction, help="give the policy "
                    "observations standardised with the simulator's state statistics (the real env's "
                    "the same way; default: the recipe's, on for the batched ones)")
    pt.add_argument("--eval-units", type=_units_list, help="units scored on the real env (default: "
                    "the trained ones)")
    pt.add_argument("--tensorboard", metavar="DIR", help="write SB3's TensorBoard log (returns, losses) "
                    "under DIR (needs `pip install persim[tensorboard]`)")
    pt.add_argument("--force", action="store_true", help="replace a policy already in --out")
    pt.add_argument("--resume", action="store_true", help="continue from the weights-only checkpoint "
                    "beside --out (same arguments)")
    pt.add_argument("--start", choices=["env", "dataset", "unit", "all"],
                    help="episode starts: the real env's initial states (default), the dataset's "
                    "episode starts, any state of this unit's trajectory, or of the whole dataset")
    pt.add_argument("--rollout-horizon", type=POSITIVE, help="cut simulated episodes after this many "
                    "steps (MBPO-style short rollouts; 5-20 with --start unit or all; default: the "
                    "real env's limit)")
    pt.add_argument("--max-disagreement", type=ascii_float, help="halt an episode once the members disagree "
                    "by more than this (MOReL-style)")
    pt.add_argument("--uncertainty-penalty", type=ascii_float, help="subtract this x disagreement from the "
                    "reward (MOPO-style)")
    pt.add_argument("--morel-kappa", type=ascii_float, help="MOReL: halt once the disagreement exceeds this "
                    "x its largest value on the model's dataset (mjrl: 3); replaces --max-disagreement")
    pt.add_argument("--halt-penalty", type=ascii_float, help="subtracted from the reward of the step an "
                    "episode halts on (with --max-disagreement or --morel-kappa; default 0)")
    pt.add_argument("--bf16", action="store_true", help="simulate with bfloat16 network weights "
                    "(fast on CPUs with AMX and on GPUs only; a warning says so elsewhere)")
    pt.add_argument("--steps", type=POSITIVE, required=True, help="simulated env steps of training, "
                    "summed over the envs")
    pt.add_argument("--out", required=True, help="output directory (policy.zip and its card "
                    "policy.json are written there; a path ending in .zip, the old spelling, is "
                    "deprecated)")
    pt.add_argument("--device", type=_device, default="cpu", help="where the learned simulator runs: "
                    + DEVICE_HELP + "; SB3's networks stay on the CPU")
    pt.add_argument("--seed", type=SEED, default=0, help=SEED_HELP)
    pt.add_argument("--episodes", type=_int_at_least(1, 100_000), default=20, help="real episodes per "
                    "unit scored after training, at most 100,000 (default 20)")
    pt.set_defaults(func=_cmd_policy_train)
    return parser


def _one_line(e: BaseException) -> str:
    """An error's message in one line: a library's own message may span many (SB3's
    distributions print the tensors they refuse)."""
    lines = str(e).strip().splitlines() or [type(e).__name__]
    return lines[0] if len(lines) == 1 else f"{lines[0].rstrip(':')} (and {len(lines) - 1} more lines)"


def _escaped(text: str) -> str:
    """``text`` with its line breaks written as ``\\n`` (a path may hold one)."""
    return text.replace("\n", "\\n").replace("\r", "\\r")


def _warning_line(message: Warning | str, category: type, filename: str, lineno: int,
                  file: Any = None, line: str | None = None) -> None:
    """``warnings.showwarning`` for the command line: one line, as errors are, above any
    progress bar; a line already said in this command is not said again."""
    from tqdm import tqdm

    text = f"persim: warning: {_escaped(str(message).strip())}"
    if text not in _SAID:
        _SAID.add(text)
        tqdm.write(text, file=sys.stderr)


#: the warning lines one command has printed (cleared as each begins)
_SAID: set[str] = set()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from persim_agent.hardware import set_threads

    try:
        set_threads(args.threads)  # before any work or worker fork
        _check_datasets_root(args)
        if hasattr(args, "backend"):   # a cluster that does not answer, before any work
            from persim_core.backend import resolve_backend
            resolve_backend(args.backend, getattr(args, "address", None))
    except ValueError as e:
        print(f"persim: error: {_escaped(str(e))}", file=sys.stderr)   # a path with a newline
        return 2
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminated) if main_thread else None
    # persim's own warnings are said once per command (not once per process and line, Python's
    # default, which hid a second command's warning in one process); the filters come back after
    caught = warnings.catch_warnings()
    caught.__enter__()
    warnings.filterwarnings("always", module=r"persim_(agent|gym|core)\b")
    warnings.showwarning = _warning_line
    _SAID.clear()
    unraisable, sys.unraisablehook = sys.unraisablehook, _swallowed_interrupt(sys.unraisablehook)
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, FileNotFoundError, FileExistsError, FloatingPointError) as e:
        raise_if_interrupted(e)   # a signal inside C code, reported as damage by a wrapper
        _close_progress_bars()   # the message on a line of its own
        why = ("; none of them takes a file (a full disk, or a file-size limit: ulimit -f)"
               if "No usable temporary directory" in str(e) else "")   # tempfile's words (torch asks)
        print(f"persim: error: {_one_line(e)}{why}", file=sys.stderr)
        return 2
    except MemoryError:
        print("persim: error: out of memory (a size beyond what this process may allocate); use "
              "smaller values", file=sys.stderr)
        return 1
    except RecursionError:   # a JSON file nested thousands deep (json's reader recurses)
        print("persim: error: an input file is nested too deeply to read (RecursionError); it is "
              "not one persim wrote", file=sys.stderr)
        return 2
    except RuntimeError as e:
        if "allocate" not in str(e):   # torch's allocator: "... you tried to allocate N bytes"
            raise
        asked = re.search(r"allocate (\d+) bytes", str(e))
        print(f"persim: error: out of memory: torch could not allocate "
              f"{f'{int(asked[1]) / 2**30:.1f} GiB' if asked else 'a tensor'} (the estimate before the "
              f"work allowed it; a memory limit or other processes took the rest); use smaller values",
              file=sys.stderr)
        return 1
    except BrokenPipeError:   # `persim ... | head`: the reader left; say nothing more, as cat does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as e:
        if e.errno in BAD_PATH_ERRORS and not isinstance(e, WriteFailed):   # an input path, as given
            print(f"persim: error: {_escaped(str(e.filename))}: {e.strerror}", file=sys.stderr)
            return 2
        if not isinstance(e, WriteFailed) and e.errno != errno.ENOSPC and e.filename is None:
            raise
        print(f"persim: error: {_escaped(_one_line(e))}", file=sys.stderr)   # EPERM, EROFS, ...
        return 1
    except KeyboardInterrupt as e:
        _close_progress_bars()
        print(f"persim: {str(e) or 'interrupted'}", file=sys.stderr)
        return 130
    finally:
        caught.__exit__(None, None, None)
        sys.unraisablehook = unraisable
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


#: errors of a path given to persim (too long a name, a link loop, a file where a folder must be)
BAD_PATH_ERRORS = (errno.ENAMETOOLONG, errno.ELOOP, errno.ENOTDIR, errno.EISDIR, errno.EACCES)


def _close_progress_bars() -> None:
    """End the bars an interruption left open, so that the message that follows has its own line."""
    from tqdm import tqdm
    for bar in list(getattr(tqdm, "_instances", ())):
        bar.close()


#: the subcommands that read the Minari datasets root, and (True) those that write datasets there
DATASET_COMMANDS = {"data": False, "train": False, "reproduce": True}


def _check_datasets_root(args: argparse.Namespace) -> None:
    """A bad ``$MINARI_DATASETS_PATH`` refused before a command that uses it starts its work."""
    if args.command in DATASET_COMMANDS:
        from persim_gym.datasets import check_datasets_root

        check_datasets_root(write=DATASET_COMMANDS[args.command]
                            or getattr(args, "data_command", None) == "build")


def _swallowed_interrupt(hook):
    """A ``sys.unraisablehook`` for a Ctrl-C or SIGTERM that arrived inside a finaliser or a
    weakref callback, where Python prints a traceback and drops it: raised again, silently, where
    the command runs (one line, exit 130); anything else goes to ``hook``."""
    def unraisable(args) -> None:
        if isinstance(args.exc_value, KeyboardInterrupt):
            import _thread   # from another thread: raised in this one it would be dropped again
            threading.Timer(0.05, _thread.interrupt_main).start()
        else:
            hook(args)
    return unraisable


def _terminated(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # SIGTERM ends a command as Ctrl-C does: checkpoints saved, no traceback


def _short(name: str, keep: int = 40) -> str:
    """A long name cut to its first and last characters, for one-line messages."""
    return name if len(name) <= keep else f"{name[:keep // 2]}...{name[-keep // 2:]}"


def _check_names(flag: str, path: str | Path, names: Sequence[str] = ()) -> None:
    """Refuse a path with a component longer than the file system takes (``NAME_MAX``, 255 bytes
    on most), before any work: every directory name in ``path``, and each file name in ``names``
    with room for the temporary name it is first written under (:func:`atomic_target`)."""
    from persim_core.files import TEMPORARY_NAME_EXTRA

    path = Path(path)
    parts = path.parts
    if any(b == ".." and a != ".." for a, b in zip(parts, parts[1:])):
        # "X/new/..": X's checks would look at a folder that is not there yet, then the writes land in X
        raise ValueError(f"{flag} {_short(str(path))}: a '..' after a folder's name names another folder "
                         f"than its checks see; write it as {os.path.normpath(path)}")
    here = next((p for p in path.parents if _exists(p)), Path("."))
    try:
        limit = os.pathconf(here, "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    parts = [(part, limit) for part in path.parts[:len(path.parts) - bool(names)]]
    parts += [(name, limit - TEMPORARY_NAME_EXTRA) for name in names]
    for part, most in parts:
        size = len(part.encode(errors="surrogateescape"))
        if size > most:
            why = ("" if most == limit
                   else f", less {TEMPORARY_NAME_EXTRA} for the temporary name it is first written under")
            raise ValueError(f"{flag} {_short(str(path))}: the name {_short(part)!r} is {size} bytes; "
                             f"at most {most} are allowed here (the file system's {limit}{why})")


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except OSError:   # a name too long for the file system, say
        return False


#: what a report flag writes; it replaces no other kind of file
REPORT_SUFFIX = {"--json": ".json", "--plot": ".png"}


def _model_files() -> tuple[str, ...]:
    """A model folder's own files (weights, summary, losses, training state, covariate map)."""
    from persim_agent.api import TRAINING_CHECKPOINT
    from persim_agent.latent import LATENT_NAME
    from persim_agent.simulator import CHECKPOINT_NAME, LOSSES_NAME, SUMMARY_NAME

    return CHECKPOINT_NAME, SUMMARY_NAME, LOSSES_NAME, TRAINING_CHECKPOINT, LATENT_NAME


def _check_report_name(flag: str, path: Path) -> None:
    """A report (``--json``, ``--plot``) ends in its suffix and replaces no model file, policy or
    dataset card, or training checkpoint state (``X.json`` beside an ``X.zip``, ``X.pt`` or
    ``X.md``, any ``*.ckpt.json``)."""
    want = REPORT_SUFFIX[flag]
    if path.suffix.lower() != want:
        raise ValueError(f"{flag} {path}: {flag} writes a {want} file; give a name ending in {want}")
    if path.name in _model_files():
        raise ValueError(f"{flag} {path}: {path.name} is a model's own file; give another name")
    if path.name.lower().endswith(".ckpt.json"):
        raise ValueError(f"{flag} {path}: the name of an interrupted training's state, which --resume "
                         f"reads; give another name")
    if want == ".json":
        for kind, suffix in (("the card of the policy", ".zip"), ("the state of", ".pt"),
                             ("the card beside", ".md")):
            if path.with_suffix(suffix).exists():
                raise ValueError(f"{flag} {path}: it is {kind} {path.with_suffix(suffix)}; give another name")


def _check_writable(flag: str, path: str | Path | None, directory: bool = True,
                    names: Sequence[str] | None = None, parent_must_exist: bool = False) -> None:
    """Refuse an output path that cannot be written, before any work is done: ``path`` (a
    directory, or with ``directory=False`` a file) or its nearest existing parent must take a file
    (with ``parent_must_exist``, the file's own directory), and no name may be too long for the
    file system (``names``: the files written beside, default the file itself)."""
    import tempfile

    from persim_gym.datasets import check_outside_datasets_root

    if path is None:
        return
    path = Path(path)
    _check_names(flag, path, [] if directory else names or [path.name])
    if not directory and path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; give a file name")
    if not directory:
        try:   # the files written beside it too: a directory or FIFO there fails after the work
            check_output_name(path, *(path.parent / n for n in names or []))
        except FileExistsError as e:
            raise ValueError(f"{flag}: {e}") from None
        if flag in REPORT_SUFFIX:
            _check_report_name(flag, path)
    check_outside_datasets_root(flag, path if directory else path.parent)
    check_outside_packages(flag, path if directory else path.parent)
    start = path if directory else path.parent
    for p in (start, *start.parents):
        if p.is_symlink() and not p.exists():   # mkdir would fail on it after the work
            raise ValueError(f"{flag} {path}: {p} is a link to {os.readlink(p)}, which does not exist; "
                             f"remove the link or create its target")
    if parent_must_exist and not start.is_dir():
        raise ValueError(f"{flag} {path}: the directory {start} does not exist; create it or give "
                         f"a path in an existing directory")
    parent = next((p for p in (start, *start.parents) if p.exists()), Path("."))
    try:   # one byte written: a full disk still makes an empty file
        with tempfile.TemporaryFile(dir=parent) as f:
            f.write(b"\0")
            f.flush()
    except OSError as e:
        raise ValueError(f"{flag} {path}: cannot write under {parent} ({e.strerror})") from None


if __name__ == "__main__":
    sys.exit(main())
