"""Dataset cards: ``datasets/cards/<env>-<policy>.md`` (+ ``.json``) per dataset, and the summary
table of ``datasets/README.md`` beside the appendix's Table 5."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from persim_core import paper
from persim_gym import family
from persim_gym.datasets import PLAIN_NAME, default_dataset_id, load_dataset, persim_metadata, statistics
from persim_core.files import (card_digest, check_output_name, exclusive_lock, keep_as_evidence,
                               read_json_file, read_regular_file, write_together)
from persim_gym.policies import POLICY_NAMES, SHIPPED_POLICIES, SHORT_NAMES, policy_sha256
from persim_core.tables import format_table

DATASETS_DIR = Path("datasets")  # the repository's, relative to where the command runs
CARDS_LOCK = ".persim-cards.lock"   # held in the output folder while cards and index are written
STATS_MARK = "<!-- stats -->"   # the index's statistics table follows this line


def check_cardable(dataset_id: str, policy: str | None = None) -> None:
    """Refuse a dataset that cannot have a card (a combined dataset's policy is none of
    persim's), from ``policy`` or its metadata alone: before any card of a command is written."""
    policy = persim_metadata(load_dataset(dataset_id))["policy"] if policy is None else policy
    if policy not in POLICY_NAMES:  # a card's name and rebuild command come from it
        raise ValueError(f"dataset {dataset_id!r} records policy {policy!r}, not one of "
                         f"{', '.join(POLICY_NAMES)}; refusing to write its card")


def write_cards(dataset_ids: list[str], out: Path | None = None, force: bool = False) -> list[Path]:
    """Write the cards of local datasets into ``out/cards`` and the index ``out/README.md``
    (default ``datasets/``): every card is made and checked first, then all files are renamed
    into place together once all are written (a refusal or a failed write leaves every one as it
    was); returns the Markdown cards' paths and the index's. A card already there that records
    other arrays or another recipe (``sha256``, ``recipe_sha256``: the dataset was rebuilt or
    damaged) is replaced only with ``force``, and then kept beside as ``<card>.replaced-<time>``."""
    out = Path(out or DATASETS_DIR)
    made_out, made_cards = not out.exists(), not (out / "cards").exists()
    kept: list[Path] = []   # the replaced files' evidence copies: removed again if the write fails
    try:   # one writer at a time: the index lists the cards present, and another's would be missing
        with exclusive_lock(out / CARDS_LOCK, f"--out {out} (a data card writing there)"):
            made = [_card(dataset_id, out / "cards", force) for dataset_id in dataset_ids]
            owner: dict[Path, str] = {}   # `a/b-v0` and `a-b-v0` name one card: neither may replace the other
            for dataset_id, (card, _) in zip(dataset_ids, made):
                for path in card:
                    if owner.setdefault(path, dataset_id) != dataset_id:
                        raise ValueError(f"datasets {owner[path]!r} and {dataset_id!r} would both be carded "
                                         f"as {path}; card them into different --out folders")
            files = {path: text for card, _ in made for path, text in card.items()}
            pending = {path: json.loads(text) for path, text in files.items() if path.suffix == ".json"}
            readme, index, replaced_index = _index(out, pending, force)
            for f in [*(f for _, replaced in made for f in replaced), *([readme] if replaced_index else [])]:
                kept.append(keep_as_evidence(f))
            (out / "cards").mkdir(parents=True, exist_ok=True)
            write_together({**files, readme: index})
    except BaseException:   # a refusal or a failed write leaves no folder it made, no copy it kept
        for copy in kept:
            if copy is not None:
                copy.unlink(missing_ok=True)
        for folder, fresh in ((out / "cards", made_cards), (out, made_out)):
            if fresh and folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        raise
    return [*(path for path in files if path.suffix == ".md"), readme]


def write_card(dataset_id: str, out_dir: Path | None = None, force: bool = False) -> Path:
    """:func:`write_cards` of one dataset into ``out_dir`` (default ``datasets/cards``), the index
    beside it; returns the card's Markdown file."""
    out_dir = Path(out_dir or DATASETS_DIR / "cards")
    return write_cards([dataset_id], out_dir.parent, force)[0]


def _card(dataset_id: str, out_dir: Path, force: bool) -> tuple[dict[Path, str], list[Path]]:
    """The card of a local dataset (its ``.json`` and ``.md`` texts by path), and the old card
    files to keep as evidence before they are replaced."""
    st = statistics(dataset_id)
    check_cardable(dataset_id, st["policy"])
    # the published datasets' cards are <env>-<policy>; any other id is named by itself, so that
    # two datasets of one env and policy never share (and silently replace) one card
    published = dataset_id == default_dataset_id(st["env_id"], st["policy"])
    stem = f"{SHORT_NAMES[st['env_id']]}-{st['policy']}" if published else dataset_id.replace("/", "-")
    if not PLAIN_NAME.fullmatch(stem):  # names read from data stay in out_dir
        raise ValueError(f"dataset {dataset_id!r} would name the card {stem!r} (not a plain file name "
                         f"inside {out_dir}); refusing")
    no_link(out_dir)
    check_output_name(out_dir / f"{stem}.json", out_dir / f"{stem}.md", out_dir.parent / "README.md")
    replaced = _check_card_is_ours(out_dir / f"{stem}.json", dataset_id, st, force)
    meta = persim_metadata(load_dataset(dataset_id))
    units = meta["units"]
    fam = family(st["env_id"])
    n = len(st["test_agent_returns"])   # fewer than 5 in a dataset built from a short --agents-file
    tested = [{k: float(v) for k, v in a.items()} for a in fam.test_agents[:n]] == units[:n]
    # the paper's returns are its test agents': beside units 0-4 only where they are those agents
    ref = paper.lookup("dataset_stats", st["env_id"], st["policy"]) if tested else None
    rows = [[k, v] for k, v in st.items() if k != "test_agent_returns"]
    origin = _provenance(st, units, published, dataset_id, meta.get("behaviour_policies"))
    text = (f"# {dataset_id}\n\n" + origin + "\n\n"
            + format_table(["field", "value"], rows) + "\n\n"
            + (f"Return of units 0-{n - 1} (the agents file's first {n}, not the family's test agents: no "
               f"paper row):\n\n" if not tested else
               "Return of the five test agents (units 0-4):\n\n" if n == 5 else
               f"Return of its {n} test agents (units 0-{n - 1}):\n\n")
            + format_table(["", *(f"unit {i}" for i in range(n))],
                           [["ours"] + st["test_agent_returns"]]
                           + ([["paper (Table 5)"] + ref["test_agent_return"][:n]] if ref else []))
            + "\n")
    fields = {**st, "md_sha256": hashlib.sha256(text.encode()).hexdigest()}
    fields["card_sha256"] = card_digest(json.loads(json.dumps(fields)))   # as it reads back
    return ({out_dir / f"{stem}.json": json.dumps(fields, indent=2) + "\n", out_dir / f"{stem}.md": text},
            replaced)


def read_card(card: Path) -> dict[str, Any]:
    """A card's fields, checked against its ``card_sha256`` and its ``.md`` against ``md_sha256``
    (a card of an older persim has neither); ValueError where it is no JSON object or either
    file was edited after it was written."""
    fields = read_json_file(card, "dataset card")
    if not isinstance(fields, dict):
        raise ValueError("not a JSON object")
    if "card_sha256" in fields and fields["card_sha256"] != card_digest(fields):
        raise ValueError("its fields were edited after it was written: they do not hash to its card_sha256")
    if "md_sha256" in fields:
        md = card.with_suffix(".md")
        try:
            text = read_regular_file(md, "dataset card", max_bytes=2**24)
        except FileNotFoundError:
            raise ValueError(f"its {md.name} was removed after it was written") from None
        if hashlib.sha256(text).hexdigest() != fields["md_sha256"]:
            raise ValueError(f"its {md.name} was edited after it was written: it does not hash to its "
                             f"md_sha256")
    return fields


def _provenance(st: dict, units: list[dict], published: bool, dataset_id: str,
                used: dict[str, str] | None) -> str:
    """Who the agents are and the command that rebuilds the same arrays: ``--agents N --seed S``
    where ``units`` (the metadata's) are the family's draw for that seed, else an agents file of
    them; prefixed by ``PERSIM_POLICY_DIR=DIR`` where the behaviour policies the build ``used``
    (names to SHA-256) are not the shipped ones."""
    fam = family(st["env_id"])
    sampled = (isinstance(st["seed"], int) and len(units) >= len(fam.test_agents)
               and [{k: float(v) for k, v in a.items()} for a in fam.sample_agents(len(units), st["seed"])]
               == units)
    named = "" if published else f" --dataset {dataset_id}"
    own = sorted(k for k, h in (used or {}).items() if _shipped_sha256(fam.env_id, k) != h)
    env = "PERSIM_POLICY_DIR=DIR " if own else ""
    base = f"{env}persim data build --env {st['env_id']} --policy {st['policy']}"
    where = (f"\n\nIts behaviour policies {', '.join(own[:3])}{' ...' if len(own) > 3 else ''} are not the "
             f"shipped ones: DIR must be a `persim behaviour train --out` folder holding policies of the "
             f"SHA-256 the dataset's `metadata.json` records (`persim.behaviour_policies`)." if own else "")
    if sampled:
        return (f"{st['units']} agents of {st['env_id']} (units 0-4: the family's test agents, the rest "
                f"uniform over the training ranges), one trajectory each, behaviour policy "
                f"`{st['policy']}`.\n\nRebuild: `{base} --agents {st['units']} --seed {st['seed']}{named}`; "
                f"the same `sha256` proves the same arrays, the same `recipe_sha256` the same env, policy, "
                f"seed and physics.{where}")
    return (f"{st['units']} agents of {st['env_id']} given by an agents file (the list `persim.units` of "
            f"the dataset's `metadata.json`, in unit order), one trajectory each, behaviour policy "
            f"`{st['policy']}`.\n\nRebuild: write that list to `agents.json`, then `{base} --agents-file "
            f"agents.json --seed {st['seed']}{named}`; the same `sha256` proves the same arrays, the same "
            f"`recipe_sha256` the same env, policy, seed and physics.{where}")


def _shipped_sha256(env_id: str, name: str) -> str | None:
    """The SHA-256 of the shipped behaviour policy ``name`` (``train-agent-N``), None if none ships."""
    try:
        return policy_sha256(env_id, int(name.removeprefix("train-agent-")), SHIPPED_POLICIES)
    except (ValueError, OSError):
        return None


def _check_card_is_ours(card: Path, dataset_id: str, st: dict[str, Any], force: bool) -> list[Path]:
    """Refuse to replace the card of another dataset (``a/b-v0`` and ``a-b-v0`` name one file),
    or, without ``force``, one recording other arrays or another unit table than the dataset's
    statistics ``st`` now; returns the files to keep beside as evidence (with ``force``). A card
    that cannot be read, or records its hashes as no string, is damaged: replaced only with
    ``force``, and kept beside too (it may be the only record of the arrays it described)."""
    if not card.exists():
        md = card.with_suffix(".md")
        if os.path.lexists(md) and not force:   # a user's notes at the card's name
            raise ValueError(f"{md} is at the name of the card of {dataset_id!r}, but no card {card.name} "
                             f"is beside it (not a card persim wrote); pass --force to replace it (it is "
                             f"kept beside), or give another --out")
        return [md] if os.path.lexists(md) else []
    try:
        old = read_card(card)
        other = old.get("dataset_id")
        recorded = {key: old.get(key) for key in ("sha256", "recipe_sha256")}
        if not all(isinstance(v, str) or v is None and k == "recipe_sha256" for k, v in recorded.items()):
            raise ValueError(f"its hashes are {recorded}, not SHA-256 strings")
    except (OSError, ValueError) as e:
        if not force:
            raise ValueError(f"dataset card {card} is damaged ({e}); pass --force to replace "
                             f"it with the card of {dataset_id!r} (the old one is kept beside it)") from None
        return [card, card.with_suffix(".md")]
    if isinstance(other, str) and other != dataset_id:
        raise ValueError(f"{card} is the card of dataset {other!r}, not of {dataset_id!r}; give another "
                         f"--out or remove that card")
    for key, was in recorded.items():
        if was is not None and was != st[key]:
            if not force:
                raise ValueError(f"dataset {dataset_id!r} is not the one its card {card} records ({key} "
                                 f"{st[key][:12]}..., the card {was[:12]}...): rebuilt or damaged; pass "
                                 f"--force to replace the card (the old one is kept beside it)")
            return [card, card.with_suffix(".md")]
    return []


def check_index_links(out_dir: Path) -> None:
    """Refuse a symbolic link at the index ``README.md`` or at a card file it is built from: an
    index of the cards in this folder, never of a file a link reaches (checked before a command
    writes any card, and by :func:`write_cards`)."""
    no_link(out_dir / "README.md")
    for card in (out_dir / "cards").glob("*.json"):
        no_link(card)


def _index(out_dir: Path, pending: dict[Path, dict[str, Any]],
           force: bool = False) -> tuple[Path, str, bool]:
    """The index ``out_dir/README.md``, its text and whether the old file is to be kept beside:
    the statistics table of the cards present, or about to be written (``pending``: card path to
    its fields), after the line ``<!-- stats -->``. Only that table is replaced: the text before
    the line and after the table is kept. A README.md without the line (or not UTF-8 text) is no
    index persim wrote: refused, or with ``force`` kept beside and given the table at its end."""
    check_index_links(out_dir)
    rows = []
    for env_id, short in SHORT_NAMES.items():
        for policy in POLICY_NAMES:
            card = out_dir / "cards" / f"{short}-{policy}.json"
            ref = paper.lookup("dataset_stats", env_id, policy)
            paper_cols = ([_fmt(ref["test_agent_return"]), ref["avg_return"], ref["avg_length"]]
                          if ref else ["-", "-", "-"])
            if not card.exists() and card not in pending:
                rows.append([short_id(env_id, policy), "not built", "", "", "",
                             *paper_cols])
                continue
            try:
                st = pending.get(card) or read_card(card)   # never a read that blocks
                rows.append([st["dataset_id"], st["units"], _fmt(st["test_agent_returns"]),
                             round(st["return_mean"], 2), round(st["length_mean"], 2),
                             *paper_cols])
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise ValueError(f"dataset card {card} is damaged ({type(e).__name__}: {e}); "
                                 f"rewrite it with `persim data card --dataset "
                                 f"{short_id(env_id, policy)} --force` where that dataset is built, "
                                 f"or remove the card") from None
    table = format_table(["dataset", "units", "test-agent returns (ours)", "avg return (ours)",
                          "avg length (ours)", "test-agent returns (paper)", "avg return (paper)",
                          "avg length (paper)"], rows)
    readme = out_dir / "README.md"
    check_output_name(readme)
    if not readme.exists():
        return readme, f"# Datasets\n\n{STATS_MARK}\n{table}\n", False
    try:
        text = read_regular_file(readme, "dataset index").decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is None or STATS_MARK not in text:
        what = "is not UTF-8 text" if text is None else f"has no line {STATS_MARK}"
        if not force:
            raise ValueError(f"{readme} {what}: not a dataset index persim wrote; pass --force to "
                             f"give it the statistics table (the old file is kept beside), or give "
                             f"another --out")
        return readme, (text or "# Datasets\n").rstrip("\n") + f"\n\n{STATS_MARK}\n{table}\n", True
    head, after = text.split(STATS_MARK, 1)
    lines = after.split("\n")
    end = 1
    while end < len(lines) and lines[end].startswith("|"):   # the old table
        end += 1
    tail = "\n".join(lines[end:])
    if tail.strip() and not tail.startswith("\n"):   # a blank line ends the table in Markdown
        tail = "\n" + tail
    return readme, f"{head}{STATS_MARK}{lines[0]}\n{table}\n{tail}", False   # the mark's line kept whole


def no_link(path: Path) -> None:
    """Refuse a symbolic link where persim reads or writes its own cards."""
    if path.is_symlink():
        raise ValueError(f"{path} is a symbolic link; persim writes its cards only where it "
                         f"made the files, so remove the link")


def short_id(env_id: str, policy: str) -> str:
    return f"persim/{SHORT_NAMES[env_id]}/{policy}-v0"


def _fmt(xs: list[float]) -> str:
    return ", ".join(f"{x:.4g}" for x in xs)
