"""Policies trained only inside learned simulators: SB3 on :class:`~persim_agent.vec_env.SimVecEnv`
(``persim policy train``).

A *recipe* names an algorithm, how many simulated episodes run side by side and the SB3
settings that go with that; every value can be overridden (``hyperparameters``). The recipes:

- ``ppo``, ``dqn``, ``sac``, ``td3``: SB3's defaults on one simulated env (the first recipes).
- ``ppo-batched``: PPO over 1024 simulated envs, Brax-style large batches (16 steps per env per
  update, 4 epochs of minibatch 4096): millions of simulated steps in minutes, since a batch of
  1024 learned-simulator steps costs about what one network forward does.
- ``sac-batched``: SAC with 32 envs per step and 8 updates per step of batch 512: fresh model
  data for every update (MBPO's lever), with rl-zoo3's Pendulum learning rate 1e-3.
- ``mopo``: ``sac-batched`` on MOPO's rollouts: 5 steps branched from any dataset state, reward
  minus 1 x the members' disagreement.

Settings were chosen on training units 10-19 only (``benchmarks/policy_rows.py --select``); the
test agents 0-4 and units 5-9 are reported side by side (``docs/results.md``).

Checkpoints are weights-only (SB3's ``get_parameters`` under ``torch.save``, read back with
``torch.load(weights_only=True)``, and a JSON of the settings); ``resume=True`` continues from
one with the same settings. An off-policy algorithm resumes with an empty replay buffer (it is
not saved), and refills it for ``learning_starts`` steps.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import io
import json
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from persim_agent.flags import DECIMAL
from persim_agent.sim_env import _load
from persim_agent.vec_env import SimVecEnv, agent_feature_table, policy_observation
from persim_core.files import (DeferredSignals, atomic_target, card_digest, digest_matches, is_sha256,
                               json_text, load_weights, parse_json, read_json_file, read_regular_file,
                               save_with_digest, write_json_atomic)


@dataclass(frozen=True)
class Recipe:
    """An SB3 algorithm with the number of simulated envs and the settings that suit it."""

    algo: str
    n_envs: int = 1
    #: SB3 constructor arguments (``policy_kwargs`` included)
    hyperparameters: Mapping[str, Any] = field(default_factory=dict)
    #: simulator options (``SimVecEnv``'s start, horizon, uncertainty_penalty, ...)
    simulator: Mapping[str, Any] = field(default_factory=dict)
    doc: str = ""


_SAC_BATCHED = {"learning_rate": 1e-3, "batch_size": 512, "train_freq": 1, "gradient_steps": 8,
                "learning_starts": 2_000, "buffer_size": 1_000_000}
RECIPES: dict[str, Recipe] = {
    "ppo": Recipe("ppo", doc="SB3's PPO defaults, one env"),
    "dqn": Recipe("dqn", doc="SB3's DQN defaults, one env"),
    "sac": Recipe("sac", doc="SB3's SAC defaults, one env"),
    "td3": Recipe("td3", doc="SB3's TD3 defaults, one env"),
    "ppo-batched": Recipe("ppo", 1024, {"n_steps": 16, "batch_size": 4096, "n_epochs": 4,
                                        "learning_rate": 3e-4, "gamma": 0.99, "gae_lambda": 0.95,
                                        "ent_coef": 0.0}, {"standardise": True},
                          doc="PPO over 1024 simulated envs, large batches"),
    "sac-batched": Recipe("sac", 32, _SAC_BATCHED, {"standardise": True},
                          doc="SAC, 32 envs and 8 updates per step"),
    "mopo": Recipe("sac", 32, _SAC_BATCHED, {"standardise": True, "start": "all", "horizon": 5,
                                             "uncertainty_penalty": 1.0},
                   doc="sac-batched on 5-step rollouts from dataset states, penalty 1 x disagreement"),
}


def recipe_for(recipe: str | None, algo: str | None) -> tuple[str, Recipe]:
    """The recipe named, or the one-env defaults of ``algo``; both given must agree."""
    if recipe is None:
        if algo is None:
            raise ValueError("give a recipe (--recipe) or an algorithm (--algo)")
        recipe = algo
    if recipe not in RECIPES:
        raise ValueError(f"recipe must be one of {', '.join(RECIPES)}, got {recipe!r}")
    r = RECIPES[recipe]
    if algo is not None and algo != r.algo:
        raise ValueError(f"recipe {recipe} trains {r.algo}, not {algo}; leave --algo out or pick another")
    return recipe, r


#: the SB3 settings checked before a model is built: (integer?, lowest, highest, what is allowed)
_HYPERPARAMETERS: dict[str, tuple[bool, float, float, str]] = {
    "learning_rate": (False, 0.0, 10.0, "a number in (0, 10]"),
    "n_steps": (True, 1, 10**7, "an integer in 1..10**7"),
    "batch_size": (True, 1, 10**7, "an integer in 1..10**7"),
    "n_epochs": (True, 1, 10**4, "an integer in 1..10**4"),
    "buffer_size": (True, 1, 10**9, "an integer in 1..10**9"),
    "learning_starts": (True, 0, 10**9, "an integer in 0..10**9"),
    "train_freq": (True, 1, 10**7, "an integer in 1..10**7"),
    "gradient_steps": (True, -1, 10**4, "-1 (as many as env steps) or an integer in 1..10**4"),
    "target_update_interval": (True, 1, 10**9, "an integer in 1..10**9"),
    "policy_delay": (True, 1, 10**4, "an integer in 1..10**4"),
    "sde_sample_freq": (True, -1, 10**7, "-1 or an integer in 0..10**7"),
    "gamma": (False, 0.0, 1.0, "a number in [0, 1]"),
    "gae_lambda": (False, 0.0, 1.0, "a number in [0, 1]"),
    "tau": (False, 0.0, 1.0, "a number in (0, 1]"),
    "clip_range": (False, 0.0, 10.0, "a number in (0, 10]"),
    "ent_coef": (False, 0.0, 1e3, "a number in [0, 1e3]"),
    "vf_coef": (False, 0.0, 1e3, "a number in [0, 1e3]"),
    "max_grad_norm": (False, 0.0, 1e6, "a number in (0, 1e6]"),
    "exploration_fraction": (False, 0.0, 1.0, "a number in [0, 1]"),
    "exploration_initial_eps": (False, 0.0, 1.0, "a number in [0, 1]"),
    "exploration_final_eps": (False, 0.0, 1.0, "a number in [0, 1]"),
    "target_policy_noise": (False, 0.0, 1e3, "a number in [0, 1e3]"),
    "target_noise_clip": (False, 0.0, 1e3, "a number in [0, 1e3]"),
    "clip_range_vf": (False, 0.0, 10.0, "null or a number in (0, 10]"),
    "target_kl": (False, 0.0, 1e3, "null or a number in (0, 1e3]"),
    "stats_window_size": (True, 1, 10**6, "an integer in 1..10**6"),
}
#: settings that may also be null (SB3: not used)
_NULLABLE = ("clip_range_vf", "target_kl")
#: settings that must be strictly above their lowest value
_ABOVE_LOWEST = ("learning_rate", "tau", "clip_range", "max_grad_norm", "clip_range_vf", "target_kl")
_BOOLEANS = ("use_sde", "normalize_advantage", "optimize_memory_usage", "use_sde_at_warmup")


def hyperparameter_problem(algo: str, hp: Mapping[str, Any], n_envs: int = 1) -> str | None:
    """What is wrong with the SB3 settings ``hp`` of ``algo`` on ``n_envs`` envs (``None``:
    nothing): each setting the recipes use by type and range, SB3's own asserts (PPO's rollout and
    minibatch of at least 2) before SB3 meets them, and ``policy_kwargs`` as cards allow it."""
    from persim_gym.policies import _algo_class, check_policy_kwargs

    reserved = {"device": "--device", "seed": "--seed", "verbose": None, "tensorboard_log": "--tensorboard",
                "policy": None, "env": None, "_init_setup_model": None}
    cls = _algo_class(algo)
    known = {k for k in inspect.signature(cls.__init__).parameters       # (never a class by name)
             if k not in ("self", *reserved) and not k.endswith("_class")}
    for key, value in hp.items():
        if key in reserved:
            flag = reserved[key]
            return (f"{key} is not an SB3 setting persim passes on" + (f"; use {flag}" if flag else ""))
        if key not in known:
            return (f"{key} is not a setting of {cls.__name__}; its settings: {', '.join(sorted(known))}")
        if key == "policy_kwargs":
            if (problem := check_policy_kwargs(value, algo)) is not None:
                return problem
        elif key in _BOOLEANS:
            if not isinstance(value, bool):
                return f"{key} must be true or false, got {json.dumps(value)[:80]}"
        elif key == "ent_coef" and algo == "sac" and isinstance(value, str):
            initial = value.removeprefix("auto_") if value.startswith("auto_") else None
            if not (value == "auto" or (initial is not None and DECIMAL.fullmatch(initial) is not None
                                        and 0 < float(initial) <= 1e3)):
                return (f"ent_coef must be a number, 'auto' or 'auto_<initial value>' with an initial "
                        f"value in (0, 1e3], got {value[:80]!r}")
        elif key in _NULLABLE and value is None:
            continue
        elif key in _HYPERPARAMETERS:
            integer, low, high, allowed = _HYPERPARAMETERS[key]
            kinds = (int,) if integer else (int, float)
            ok = (not isinstance(value, bool) and isinstance(value, kinds) and np.isfinite(value)
                  and low <= value <= high and not (key in _ABOVE_LOWEST and value == low)
                  and not (key == "gradient_steps" and value == 0))
            if not ok:
                return f"{key} must be {allowed}, got {json.dumps(value)[:80]}"
        else:   # a setting with no check here never reaches SB3, whose asserts come mid-training
            checked = sorted(k for k in known if k in _HYPERPARAMETERS or k in _BOOLEANS
                             or k in ("policy_kwargs", "ent_coef"))
            return (f"{key} is a setting of {cls.__name__} persim does not check, so it is not passed "
                    f"on; the settings it checks: {', '.join(checked)}")
    if algo == "ppo":
        if hp.get("n_steps", 2048) * n_envs < 2:
            return (f"n_steps x n_envs must be at least 2 (PPO normalises advantages), "
                    f"got {hp['n_steps']} x {n_envs}")
        if hp.get("batch_size", 64) < 2:
            return f"batch_size must be at least 2 for PPO, got {hp['batch_size']}"
    return None


class _PolicyObservation(gym.ObservationWrapper):
    """The real env's observation as the policy saw it in the simulator: standardised with the
    simulator's state statistics (``sim``, or None: as is), the agent's features appended."""

    def __init__(self, env: gym.Env, sim: Any, features: np.ndarray | None):
        super().__init__(env)
        self.sim, self.features = sim, features
        k = 0 if features is None else len(features)
        low, high = env.observation_space.low, env.observation_space.high
        if sim is not None:
            low, high = np.full_like(low, -np.inf), np.full_like(high, np.inf)
        self.observation_space = gym.spaces.Box(np.concatenate([low, np.full(k, -np.inf)]).astype(np.float32),
                                                np.concatenate([high, np.full(k, np.inf)]).astype(np.float32))

    def observation(self, obs: np.ndarray) -> np.ndarray:
        if self.sim is not None:
            obs = policy_observation(self.sim, obs[None]).numpy()[0]
        obs = obs.astype(np.float32)
        return obs if self.features is None else np.concatenate([obs, self.features.astype(np.float32)])


def real_env(sim, unit: int, features: np.ndarray | None = None, standardise: bool = False) -> gym.Env:
    """The real env of ``sim``'s ``unit`` with the observation a policy trained in
    :class:`SimVecEnv` takes (``standardise``, ``features``: as it was trained)."""
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make(sim.env_id, **sim.units[unit]))
    if features is None and not standardise:
        return env
    return _PolicyObservation(env, sim if standardise else None, features)


def evaluate_on_real_env(agent: Any, sim, units: Sequence[int], episodes: int, seed: int = 10_000,
                         features: np.ndarray | None = None, standardise: bool = False
                         ) -> list[dict[str, Any]]:
    """Deterministic returns of ``agent`` on the real env of each unit (SB3's ``evaluate_policy``,
    episodes seeded from ``seed + unit``); ``features`` (U, k): the agent features per unit."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    rows = []
    for i, unit in enumerate(units):
        f = None if features is None else features[i]
        venv = DummyVecEnv([lambda u=unit, f=f: real_env(sim, u, f, standardise)])
        venv.seed(seed + int(unit))
        rets, _ = evaluate_policy(agent, venv, n_eval_episodes=episodes, deterministic=True,
                                  return_episode_rewards=True)
        venv.close()
        rows.append({"unit": int(unit), "params": dict(sim.units[unit]), "returns": [float(r) for r in rets],
                     "mean_return": float(np.mean(rets)), "std_return": float(np.std(rets)),
                     "episodes": episodes})
    return rows


def _card_problem(card: Any, env_id: str | None) -> str | None:
    """What is wrong with a card of :func:`train_in_simulator` (``None``: nothing)."""
    from persim_gym.policies import ALGOS, check_policy_kwargs

    if not isinstance(card, dict):
        return f"must hold a JSON object, got {type(card).__name__}"

    def count(v: Any) -> bool:
        return type(v) is int and 0 <= v < 2**63
    fields: dict[str, tuple[Callable[[Any], bool], str]] = {
        "env_id": (lambda v: isinstance(v, str), "a string"),
        "recipe": (lambda v: v in RECIPES, f"one of {', '.join(RECIPES)}"),
        "algo": (lambda v: v in ALGOS, f"one of {', '.join(ALGOS)}"),
        "hyperparameters": (lambda v: isinstance(v, dict), "a JSON object"),
        "simulator_options": (lambda v: isinstance(v, dict), "a JSON object"),
        "agent_features": (lambda v: isinstance(v, bool), "true or false"),
        "units": (lambda v: isinstance(v, list) and bool(v) and all(map(count, v)),
                  "a non-empty list of unit numbers"),
        "n_envs": (lambda v: count(v) and v > 0, "a positive integer"),
        "seed": (count, "a non-negative integer"), "steps": (count, "a non-negative integer"),
        "num_timesteps": (count, "a non-negative integer"),
        "policy_sha256": (is_sha256,
                          "the SHA-256 of its zip (64 hex digits; cards before it: retrain)")}
    for key, (ok, allowed) in fields.items():
        if key not in card:
            return f"lacks the field {key!r}"
        if not ok(card[key]):
            return f"{key} must be {allowed}, got {json.dumps(card[key])[:80]}"
    if env_id is not None and card["env_id"] != env_id:
        return f"env_id is {card['env_id']!r}, but the model simulates {env_id}"
    standardise = card["simulator_options"].get("standardise", False)
    if not isinstance(standardise, bool):
        return f"simulator_options standardise must be true or false, got {json.dumps(standardise)[:80]}"
    if (problem := hyperparameter_problem(card["algo"], card["hyperparameters"], card["n_envs"])) is not None:
        return f"hyperparameters: {problem}"
    return check_policy_kwargs(card.get("policy_kwargs"), card["algo"])


#: the zip entry of a policy from :func:`train_in_simulator` recording what its card must say
SHAPING_ENTRY = "persim-settings.json"


def _shaping(card: Mapping[str, Any]) -> dict[str, Any]:
    """The card fields that shape the policy's network and observations."""
    hp = card["hyperparameters"]
    return {"env_id": card.get("env_id"), "algo": card["algo"], "policy_kwargs": hp.get("policy_kwargs"),
            "use_sde": hp.get("use_sde", False), "agent_features": card["agent_features"],
            "standardise": card["simulator_options"].get("standardise", False)}


def trained_in_simulator(path: str | Path) -> bool:
    """Whether the zip at ``path`` holds the settings entry :func:`train_in_simulator` writes:
    such a policy is read only through its full card (a card with its ``recipe`` emptied sent it
    to the plain loader, which skips the settings it was trained with)."""
    try:
        with zipfile.ZipFile(io.BytesIO(read_regular_file(path, "policy file"))) as z:
            return SHAPING_ENTRY in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def _check_card_matches(path: str | Path, card: Mapping[str, Any]) -> None:
    """Refuse a card that records another zip (its SHA-256) or whose shaping fields differ from
    those the zip recorded (a zip written before that entry existed has none to compare)."""
    data = read_regular_file(path, "policy file")    # a FIFO is refused, never waited on
    if card["policy_sha256"] != hashlib.sha256(data).hexdigest():
        raise ValueError(f"policy card {Path(path).with_suffix('.json')} records another "
                         f"{Path(path).name} (its SHA-256 differs); retrain, or restore the pair")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            if SHAPING_ENTRY not in z.namelist():
                return
            if z.getinfo(SHAPING_ENTRY).file_size > 2**20:   # a few hundred bytes when persim writes it
                raise ValueError(f"its {SHAPING_ENTRY} would inflate beyond 1 MiB")
            saved = parse_json(z.read(SHAPING_ENTRY), f"{path}'s {SHAPING_ENTRY}")
    except (OSError, zipfile.BadZipFile, ValueError) as e:
        why = str(e) if "twice" in str(e) or "inflate" in str(e) else type(e).__name__
        raise ValueError(f"{path} is not a policy zip with readable settings ({why})") from None
    own = _shaping(card)
    diff = [k for k in own if not isinstance(saved, dict) or saved.get(k) != own[k]]
    if diff:
        raise ValueError(f"policy card {Path(path).with_suffix('.json')}: {', '.join(diff)} "
                         f"{'differs' if len(diff) == 1 else 'differ'} from "
                         f"what {Path(path).name} was trained with; restore the card or retrain")


def sealed(card: dict[str, Any]) -> dict[str, Any]:
    """``card`` with its ``card_sha256``: the digest of its other fields as they read back, so
    that a field edited afterwards (say ``simulator_sha256``, to use a standardised policy in
    another simulator) is refused at every read."""
    return {**card, "card_sha256": card_digest(json.loads(json_text(card)))}


def _check_card_digest(path: str | Path, card: Mapping[str, Any]) -> None:
    """Refuse a card without its ``card_sha256`` or whose fields no longer hash to it (checked
    after the field-by-field checks, whose messages say more)."""
    recorded = card.get("card_sha256")
    if not is_sha256(recorded):
        raise ValueError(f"policy card {Path(path).with_suffix('.json')} has no card_sha256 (the digest of "
                         f"its fields; cards of persim before it: retrain the policy)")
    if recorded != card_digest(dict(card)):
        raise ValueError(f"policy card {Path(path).with_suffix('.json')}: its fields were edited after it "
                         f"was written (they do not hash to its card_sha256); restore the card or retrain")


def read_policy_card(path: str | Path, env_id: str | None = None) -> dict[str, Any]:
    """The card (``.json`` beside the ``.zip``) of a policy written by :func:`train_in_simulator`,
    every field it is read for checked by type and value (``env_id``: the model's, which it must
    name); one ValueError naming the file and the field otherwise."""
    card_path = Path(path).with_suffix(".json")
    try:
        card = read_json_file(card_path, "policy card")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"policy card {card_path} cannot be read as JSON ({type(e).__name__})") from None
    if (problem := _card_problem(card, env_id)) is not None:
        raise ValueError(f"policy card {card_path}: {problem}")
    _check_card_matches(path, card)
    _check_card_digest(path, card)
    return card


def policy_actor(path: str | Path, card: Mapping[str, Any], sim, unit: int,
                 base_units: int | None = None) -> Callable[[np.ndarray], Any]:
    """``act(real_obs)`` of a policy file written by :func:`train_in_simulator` (its ``card``
    names the algorithm, the settings that shape the network, and whether the observations were
    standardised or carry agent features): its weights (``torch.load(weights_only=True)`` of the
    zip's ``policy.pth``) in an SB3 model built for those observations, fed the real env's
    observation transformed as in training (``sim``: the model it was trained in; ``base_units``:
    see :func:`~persim_agent.vec_env.agent_feature_table`, for a unit added from ``latent.pt``)."""
    from persim_gym.policies import load_weights

    if (problem := _card_problem(card, sim.env_id)) is not None:
        raise ValueError(f"policy card {Path(path).with_suffix('.json')}: {problem}")
    _check_card_matches(path, card)
    _check_card_digest(path, card)
    standardise = card["simulator_options"].get("standardise", False)
    if (standardise or card["agent_features"]) and card.get("simulator_sha256") != sim.weights_sha256:
        sees = "standardised by" if standardise else "with agent features from"
        raise ValueError(f"policy {path} sees observations {sees} the simulator it was trained in "
                         f"({card.get('model')}), and this one is another; evaluate it with that model")
    features = agent_feature_table(sim, [unit], base_units)[0] if card["agent_features"] else None
    env = real_env(sim, unit, features, standardise)
    hp = card["hyperparameters"]
    extra = {"use_sde": hp["use_sde"]} if "use_sde" in hp else {}
    model = load_weights(path, sim.env_id, card["algo"], hp.get("policy_kwargs"), env=env,
                         sha256=card["policy_sha256"], **extra)   # the bytes checked are those loaded
    transform = env.observation if isinstance(env, gym.ObservationWrapper) else (lambda o: o)
    return lambda obs: model.predict(transform(np.asarray(obs)), deterministic=True)[0]


def _check_training_memory(sim, algo: str, hp: Mapping[str, Any], n_envs: int, given: bool) -> None:
    """Refuse, before anything is allocated, ``n_envs`` simulated envs (about 2 KiB each besides
    the members' batched states) and ``algo``'s buffer (PPO: ``n_steps`` x ``n_envs`` rollout rows;
    the others: ``buffer_size`` transitions) that would need more than half this machine's memory."""
    from persim_core.files import check_memory

    obs, act = sim.state_dim + 8, int(np.prod(sim.action_shape or (1,)))   # + agent features
    per_env = 2048 + 4 * 4 * (sim.members + 2) * (obs + act)
    if algo == "ppo":
        rows, name, value = hp.get("n_steps", 2048) * n_envs, "n_steps", hp.get("n_steps", 2048)
        buffer = rows * 4 * (obs + act + 6)
    else:
        name, value = "buffer_size", hp.get("buffer_size", 1_000_000)
        buffer = value * 4 * (2 * obs + act + 3)
    check_memory("n_envs", n_envs, n_envs * per_env)
    check_memory(f"n_envs={n_envs}, {name}" if given else name, value, n_envs * per_env + buffer)
    # the networks (actor and critics, off-policy with their targets: weights, gradients, Adam's
    # moments, a checkpoint's copy) and one batch's activations: net_arch 16 x 4096 and
    # batch_size 10**7 passed the checks above and failed mid-training
    arch = (hp.get("policy_kwargs") or {}).get("net_arch", [256, 256] if algo != "ppo" else [64, 64])
    layers = [list(v) for v in arch.values()] if isinstance(arch, dict) else [list(arch)]
    copies = 2 if algo == "ppo" else 6   # ppo: actor + value; sac/td3: actor, two critics, targets
    params = sum(sum(a * b for a, b in zip([obs + act, *w], [*w, 1])) for w in layers) * copies
    widths = sum(sum(w) for w in layers) * copies
    batch = hp.get("batch_size", 64 if algo == "ppo" else 256)
    check_memory("batch_size", batch, params * 4 * 5 + batch * widths * 4 * 3,
                 label=f"batch_size {batch} with net_arch {json.dumps(arch)[:60]}")


def _checkpoint_paths(out: Path) -> tuple[Path, Path]:
    return out.with_suffix(".ckpt.pt"), out.with_suffix(".ckpt.json")


def _save_checkpoint(agent: Any, out: Path, settings: dict[str, Any]) -> None:
    weights, state = _checkpoint_paths(out)
    save_with_digest(weights, {"parameters": agent.get_parameters(),
                               "num_timesteps": int(agent.num_timesteps)})
    # the model as an absolute path too: a resume may name it another way (relative, via ./)
    write_json_atomic(state, {"settings": settings, "num_timesteps": int(agent.num_timesteps),
                              "model_path": str(Path(settings["model"]).resolve())})


def check_checkpoint(out: str | Path) -> None:
    """Refuse ``--resume`` when no checkpoint lies beside the policy file ``out``."""
    weights, state = _checkpoint_paths(Path(out).with_suffix(".zip"))
    if not weights.exists() or not state.exists():
        raise FileNotFoundError(f"--resume: no checkpoint {weights.name} / {state.name} beside {out}")


def _load_checkpoint(agent: Any, out: Path, settings: dict[str, Any]) -> int:
    """Restore ``agent`` from ``out``'s checkpoint (weights only) and return its step count."""
    weights, state = _checkpoint_paths(out)
    check_checkpoint(out)
    try:
        record = read_json_file(state, "policy checkpoint state")
        saved = dict(record["settings"])
        if record.get("model_path") == str(Path(settings["model"]).resolve()):
            saved["model"] = settings["model"]          # the same model, spelt another way
    except (OSError, ValueError, KeyError, TypeError):
        raise ValueError(f"--resume: {state} is not a policy checkpoint's state") from None
    if saved != json.loads(json.dumps(settings)):
        diff = sorted(k for k in set(saved) | set(settings) if saved.get(k) != settings.get(k))
        raise ValueError(f"--resume: the checkpoint beside {out} was made with other settings "
                         f"({', '.join(diff)})")
    try:
        payload = load_weights(io.BytesIO(read_regular_file(weights, "--resume: policy checkpoint")))
        intact = digest_matches(payload)
        params, steps = payload["parameters"], int(payload["num_timesteps"])
    except Exception as e:   # torch.load raises several types for a damaged or foreign file
        why = str(e) if "not a regular file" in str(e) else type(e).__name__
        raise ValueError(f"--resume: {weights} is not a policy checkpoint ({why})") from None
    if not intact:
        raise ValueError(f"--resume: {weights} is damaged (its digest does not match its tensors); "
                         f"train without --resume")
    most = settings["steps"] + agent.n_envs * settings["hyperparameters"].get("n_steps", 2048)
    if not 0 <= steps <= most or steps % agent.n_envs:
        raise ValueError(f"--resume: {weights}: num_timesteps must be a multiple of n_envs "
                         f"{agent.n_envs} in 0..{most} (this run's steps and one rollout), got {steps}")
    _check_checkpoint_tensors(agent, weights, params)
    try:
        agent.set_parameters(params, exact_match=True, device="cpu")
    except (ValueError, KeyError, RuntimeError) as e:
        raise ValueError(f"--resume: {weights} does not fit this policy ({type(e).__name__})") from None
    agent.num_timesteps = steps
    return agent.num_timesteps


def _check_checkpoint_tensors(agent: Any, weights: Path, params: Any) -> None:
    """Refuse non-finite weights and optimizer states that do not fit ``agent``'s parameters
    (Adam's moments of another shape: SB3 would load them and fail inside ``learn``)."""
    from stable_baselines3.common.save_util import recursive_getattr

    from persim_agent.training import check_optimizer_state

    if not isinstance(params, dict) or set(params) != set(agent.get_parameters()):
        raise ValueError(f"--resume: {weights} does not hold this policy's parameters "
                         f"({', '.join(sorted(agent.get_parameters()))})")
    for name, value in params.items():
        target = recursive_getattr(agent, name)
        if isinstance(target, torch.optim.Optimizer):
            check_optimizer_state(weights, value, target)
        elif not isinstance(value, dict) or not all(
                isinstance(v, torch.Tensor) and (not v.is_floating_point() or bool(torch.isfinite(v).all()))
                for v in value.values()):
            raise ValueError(f"--resume: {weights}: {name} holds non-finite or non-tensor weights; "
                             f"train without --resume")


def train_in_simulator(model: str | Path, units: int | Sequence[int], algo: str | None = None,
                       steps: int | None = None, out: str | Path = "policy.zip", recipe: str | None = None,
                       n_envs: int | None = None, hyperparameters: Mapping[str, Any] | None = None,
                       agent_features: bool = False, seed: int = 0, eval_units: Sequence[int] | None = None,
                       eval_episodes: int = 20, progress: bool = False, resume: bool = False,
                       checkpoint_every: int | None = None, threads: int | None = 1,
                       tensorboard: str | Path | None = None, **simulator: Any) -> dict[str, Any]:
    """Train an SB3 agent only inside the learned simulators of ``units`` (one unit: a policy for
    that agent; several: one policy for all of them, agent-conditioned with ``agent_features``),
    save it atomically to ``out`` (``.zip``, read back weights-only through its card ``.json``),
    and score it on the real env of each of ``eval_units`` (default: ``units``). ``steps`` are
    simulated steps summed over the envs; ``simulator`` options go to :class:`SimVecEnv` over the
    recipe's; ``tensorboard``: a directory for SB3's own TensorBoard log (needs the
    ``tensorboard`` package, ``pip install persim[tensorboard]``). Returns the card."""
    from stable_baselines3.common.callbacks import BaseCallback

    from persim_agent.training import check_tensorboard, tensorboard_logger
    if tensorboard is not None:
        check_tensorboard("--tensorboard")

    from persim_gym.policies import _algo_class, check_sb3_steps, quiet_logger

    name, rec = recipe_for(recipe, algo)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if isinstance(eval_episodes, bool) or not isinstance(eval_episodes, int) or eval_episodes < 1:
        raise ValueError(f"eval_episodes must be a positive integer, got {eval_episodes!r}")
    if checkpoint_every is not None and (isinstance(checkpoint_every, bool) or checkpoint_every < 1):
        raise ValueError(f"checkpoint_every must be a positive number of steps, got {checkpoint_every!r}")
    unit_list = [int(units)] if isinstance(units, (int, np.integer)) else [int(u) for u in units]
    options = {**rec.simulator, **{k: v for k, v in simulator.items() if v is not None}}
    hp = {**rec.hyperparameters, **(hyperparameters or {})}
    if options.get("shaping"):
        options.setdefault("shaping_gamma", hp.get("gamma", 0.99))   # the algorithm's discount
    num_envs = n_envs or rec.n_envs
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"n_envs must be a positive integer, got {num_envs!r}")
    if (problem := hyperparameter_problem(rec.algo, hp, num_envs)) is not None:
        raise ValueError(f"hyperparameters: {problem}")
    sim = _load(model, options.get("device", "cpu"))
    for arg, given in (("units", unit_list), ("eval_units", eval_units)):   # before the training
        try:
            if given is not None:
                sim.check_units([int(u) for u in given])
        except ValueError as e:
            raise ValueError(f"{arg} (--{arg.replace('_', '-')}): {e}") from None
    eval_units = unit_list if eval_units is None else [int(u) for u in eval_units]
    _check_training_memory(sim, rec.algo, hp, num_envs, n_envs is not None)
    venv = SimVecEnv(sim, unit_list, num_envs=num_envs, agent_features=agent_features,
                     seed=seed, threads=threads, **options)
    discrete = venv.discrete
    allowed = ("ppo", "dqn") if discrete else ("ppo", "sac", "td3")
    if rec.algo not in allowed:
        raise ValueError(f"algo must be one of {', '.join(allowed)} for this action space, got {rec.algo!r}")
    check_sb3_steps(rec.algo, hp, num_envs, steps)   # the last check: a warning here precedes the work
    out = Path(out).with_suffix(".zip")
    settings = {"model": str(model), "units": unit_list, "recipe": name, "algo": rec.algo,
                "n_envs": num_envs, "hyperparameters": hp, "agent_features": agent_features,
                "simulator_options": options, "seed": seed, "steps": steps,
                # the very simulator: a --resume after the model was retrained in place is refused
                "simulator_sha256": sim.weights_sha256}
    try:
        agent = _algo_class(rec.algo)("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **hp)
    except TypeError as e:
        raise ValueError(f"hyperparameters: {e}") from None
    log = None
    if tensorboard is None:
        quiet_logger(agent)
    else:   # SB3's own run folders, <out's stem>_<N>: a new N per training, the last on --resume
        from stable_baselines3.common.utils import get_latest_run_id
        run = get_latest_run_id(str(tensorboard), out.stem) + (0 if resume else 1)
        log = tensorboard_logger(Path(tensorboard) / f"{out.stem}_{max(run, 1)}")
        agent.set_logger(log)
    done = _load_checkpoint(agent, out, settings) if resume else 0
    every = checkpoint_every or max(steps // 20, venv.num_envs)

    class Checkpoint(BaseCallback):
        def __init__(self):
            super().__init__()
            self.last = done

        def _on_step(self) -> bool:
            if self.num_timesteps - self.last >= every:
                _save_checkpoint(self.model, out, settings)
                self.last = self.num_timesteps
            return True

    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        if steps > done:
            agent.learn(total_timesteps=steps - done, progress_bar=progress, callback=Checkpoint(),
                        reset_num_timesteps=not resume)
    finally:
        if log is not None:
            log.close()
    seconds = time.perf_counter() - t0
    # the zip and its card replace an old pair together, after the evaluation (an interrupted one
    # keeps the old pair); the card records the zip's SHA-256, so no other pair is ever read
    deferred = DeferredSignals()
    with contextlib.ExitStack() as stack:
        stack.callback(deferred.end)
        tmp = stack.enter_context(atomic_target(out))
        card = sealed(_evaluate_and_describe(agent, tmp, sim, settings, hp, seconds, eval_units,
                                             eval_episodes, agent_features, options))
        stack.enter_context(atomic_target(out.with_suffix(".json"))).write_text(
            json_text(card))
        deferred.begin()   # the two renames that follow are not parted by Ctrl-C or SIGTERM
    for f in _checkpoint_paths(out):
        f.unlink(missing_ok=True)   # finished: the policy file replaces its checkpoint
    return card


def _evaluate_and_describe(agent: Any, zip_file: Path, sim, settings: dict[str, Any], hp: Mapping[str, Any],
                           seconds: float, eval_units: list[int], eval_episodes: int, agent_features: bool,
                           options: Mapping[str, Any]) -> dict[str, Any]:
    """Save ``agent`` to ``zip_file``, score it on the real env, and return its card."""
    from persim_gym.policies import same_bytes_zip

    agent.save(zip_file)
    with zipfile.ZipFile(zip_file, "a") as z:   # what the card must say (policy_actor compares)
        z.writestr(SHAPING_ENTRY, json.dumps(_shaping({"env_id": sim.env_id, **settings})))
    same_bytes_zip(zip_file)
    feats = agent_feature_table(sim, eval_units) if agent_features else None
    standardise = bool(options.get("standardise"))
    rows = evaluate_on_real_env(agent, sim, eval_units, eval_episodes, features=feats,
                                standardise=standardise)
    obs = real_env(sim, eval_units[0], None if feats is None else feats[0], standardise).reset(seed=0)[0]
    agent.predict(obs, deterministic=True)
    t1 = time.perf_counter()
    for _ in range(200):
        agent.predict(obs, deterministic=True)
    card = {"env_id": sim.env_id, **settings, "policy_kwargs": hp.get("policy_kwargs"),
            "train_seconds": round(seconds, 1), "num_timesteps": int(agent.num_timesteps),
            "gradient_updates": int(getattr(agent, "_n_updates", 0)), "eval_episodes": eval_episodes,
            "ms_per_action": round(1000 * (time.perf_counter() - t1) / 200, 3), "results": rows}
    if len(rows) == 1:   # one agent: its figures at the top level too
        card.update(unit=rows[0]["unit"], params=rows[0]["params"], real_return_mean=rows[0]["mean_return"],
                    real_return_std=rows[0]["std_return"])
    card["policy_sha256"] = hashlib.sha256(zip_file.read_bytes()).hexdigest()
    return card
