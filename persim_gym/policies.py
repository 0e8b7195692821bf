"""Behaviour policies of the offline datasets, and the unseen test policies.

``random`` acts uniformly. ``pure`` acts with the stable-baselines3 policy trained on the
policy-training agent nearest to the unit (covariates normalised by their ranges); ``pure-eps20``
and ``pure-eps40`` replace its action by a uniform one with probability 0.2 / 0.4. The test policy
of each family, trained on the default agent, produces the actions of the prediction metric and
never acts in the datasets.

The trained policies ship with the package in ``persim_gym/data/policies/<env>/`` (SB3 ``.zip``
plus a JSON card). ``persim behaviour train --env ENV_ID --out DIR`` retrains them into ``DIR``;
``PERSIM_POLICY_DIR=DIR`` makes persim use the policies found there before the shipped ones.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import persim_gym
from persim_gym.family import PolicyTraining as TrainingPreset, families, family
from persim_core import files
from persim_core.files import atomic_target, read_json_file, torch_bytes, write_json_atomic

POLICY_NAMES = ("random", "pure", "pure-eps20", "pure-eps40")
_EPSILON = {"random": 1.0, "pure": 0.0, "pure-eps20": 0.2, "pure-eps40": 0.4}
#: dataset and file name of each family (``persim/<short>/<policy>-v0``)
SHORT_NAMES = {f.env_id: f.short_name for f in families()}
#: how each family's behaviour and test policies are trained (declared in its env module)
PRESETS: dict[str, TrainingPreset] = {f.env_id: f.policy_training for f in families()
                                      if f.policy_training}


SHIPPED_POLICIES = Path(__file__).resolve().parent / "data" / "policies"


def policy_dir() -> Path:
    """Where policies are looked up first: ``$PERSIM_POLICY_DIR``, else the shipped ones. A
    variable naming something that is not a directory is refused (a missing one is where
    ``persim behaviour train`` writes; until then the shipped policies serve)."""
    given = os.environ.get("PERSIM_POLICY_DIR")
    if given and os.path.lexists(given) and not Path(given).is_dir():
        raise ValueError(f"$PERSIM_POLICY_DIR {given} is not a directory; set it to the folder of "
                         f"`persim behaviour train --out`, or unset it")
    return Path(given or SHIPPED_POLICIES)


def policy_path(env_id: str, which: int | str, root: str | Path | None = None) -> Path:
    """File of policy-training agent ``which`` (an index) or of the test policy (``"test"``):
    under ``root`` if given, else the first of :func:`policy_dir` and the shipped policies that
    holds it."""
    name = "test-policy" if which == "test" else f"train-agent-{int(which)}"
    rel = Path(SHORT_NAMES[family(env_id).env_id]) / f"{name}.zip"
    if root is not None:
        return Path(root) / rel
    own = policy_dir() / rel
    if os.path.lexists(own.with_suffix(".json")) and not own.exists():   # a pair half gone: no fallback
        raise ValueError(f"policy card {own.with_suffix('.json')} has no {own.name} beside it; restore "
                         f"the pair or retrain it with `persim behaviour train`")
    return next((d / rel for d in (policy_dir(), SHIPPED_POLICIES) if (d / rel).exists()), own)


def load_policy(env_id: str, which: int | str):
    """The SB3 model of :func:`policy_path`, rebuilt from its card without executing anything in
    the file (:func:`load_weights`); clear error if it was never trained."""
    path = policy_path(env_id, which)
    if not path.exists():
        raise FileNotFoundError(f"no trained policy at {path}; train it with "
                                f"`persim behaviour train --env {env_id}`")
    card = read_card(path.with_suffix(".json"))
    return load_weights(path, family(env_id).env_id, card["algo"],
                        card["hyperparameters"].get("policy_kwargs"), sha256=card["policy_sha256"])


def policy_sha256(env_id: str, which: int | str, root: str | Path | None = None) -> str:
    """The SHA-256 its card records for the policy :func:`policy_path` finds (under ``root``
    if given), which :func:`load_weights` checks against the file."""
    return read_card(policy_path(env_id, which, root).with_suffix(".json"))["policy_sha256"]


def behaviour_sources(env_id: str, units: list[Mapping[str, float]]) -> list[int]:
    """The policy-training agents whose policies act for ``units`` (the nearest to each)."""
    fam = family(env_id)
    return sorted({fam.nearest(a, fam.policy_training_agents) for a in units})


ALGOS = ("dqn", "td3", "sac", "ppo")
_TEXT, _OBJECT, _NUMBER, _INT, _TEXT_OR_NULL = ("a string", "a JSON object", "a finite number",
                                                "an integer", "a string or null")
#: what each field of a card written by :func:`train_policy` must be (``package_version`` optional)
_CARD_FIELDS = {"env_id": _TEXT, "which": _TEXT, "agent": _OBJECT, "algo": _TEXT, "steps": _INT,
                "seed": _INT, "target": _NUMBER, "train_seconds": _NUMBER, "eval_episodes": _INT,
                "return_mean": _NUMBER, "return_std": _NUMBER, "init": _TEXT_OR_NULL,
                "hyperparameters": _OBJECT, "policy_sha256": _TEXT}
#: the net_arch keys SB3 reads from a dict (actor, critic, Q-function)
_NET_ARCH_KEYS = ("pi", "vf", "qf")


def _is(value: Any, kind: str) -> bool:
    """Whether a JSON ``value`` is of ``kind`` (one of the descriptions above)."""
    if kind in (_NUMBER, _INT):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        return isinstance(value, int) or (kind == _NUMBER and math.isfinite(value))
    return isinstance(value, {_TEXT: str, _OBJECT: dict, _TEXT_OR_NULL: (str, type(None))}[kind])


#: the widest layer a card may ask for (persim's own policies use 64-256; a card is data, and a
#: width of 10**9 would be an allocation of exabytes)
MAX_LAYER_WIDTH = 4096


def _layers(value: Any) -> bool:
    return isinstance(value, list) and len(value) <= 16 and all(
        type(n) is int and 0 < n <= MAX_LAYER_WIDTH for n in value)


#: the networks a ``net_arch`` dict names, per algorithm (DQN takes a list only); SB3 gives a
#: network a dict leaves out no hidden layer at all, and asserts on a missing actor mid-build
_NET_ARCH_DICT = {"ppo": ("pi", "vf"), "sac": ("pi", "qf"), "td3": ("pi", "qf")}


def check_policy_kwargs(value: Any, algo: str | None = None) -> str | None:
    """What is wrong with a card's ``policy_kwargs`` (``None``: nothing). Only what persim writes
    is allowed: absent, or ``{"net_arch": ...}`` with a list of positive layer widths or a dict of
    such lists under ``pi``/``vf``/``qf``; nothing that names a class or callable for SB3 to use.
    With ``algo`` a dict must name exactly that algorithm's networks (:data:`_NET_ARCH_DICT`)."""
    if value is None:
        return None
    if not isinstance(value, dict) or set(value) - {"net_arch"}:
        return (f"policy_kwargs may only hold 'net_arch', got {json.dumps(value)[:80]} (a class or "
                f"callable named in a card is never used)")
    arch = value.get("net_arch", [])
    if not (_layers(arch) or (isinstance(arch, dict) and set(arch) <= set(_NET_ARCH_KEYS)
                              and all(map(_layers, arch.values())))):
        return (f"policy_kwargs net_arch must be a list of at most 16 layer widths in 1..{MAX_LAYER_WIDTH}, "
                f"or a dict of such lists under {'/'.join(_NET_ARCH_KEYS)}, got {json.dumps(arch)[:80]}")
    if algo is not None and isinstance(arch, dict) and set(arch) != set(_NET_ARCH_DICT.get(algo, ())):
        wanted = _NET_ARCH_DICT.get(algo)
        return (f"policy_kwargs net_arch for {algo.upper()} must be a list of layer widths"
                + (f" or a dict naming exactly {' and '.join(wanted)}" if wanted else "")
                + f", got {json.dumps(arch)[:80]}")
    return None


def read_card(path: str | Path) -> dict[str, Any]:
    """A behaviour or test policy's JSON card (as :func:`train_policy` writes it), checked once
    here for every reader: a missing, unreadable, non-JSON or malformed card (a field missing or of
    the wrong type, an unknown algo, ``policy_kwargs`` beyond what persim writes) is one
    ValueError naming the file and what is wrong."""
    path = Path(path)
    try:
        card = read_json_file(path, "policy card")      # a FIFO or device is refused, not read
    except FileNotFoundError:
        raise ValueError(f"policy card {path} does not exist (it belongs beside its .zip); retrain "
                         f"the policy with `persim behaviour train`") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"policy card {path} is not valid JSON ({e})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"policy card {path} cannot be read ({type(e).__name__})") from None
    if not isinstance(card, dict):
        raise ValueError(f"policy card {path} must hold a JSON object, got {type(card).__name__}")
    for key, kind in _CARD_FIELDS.items():
        if key not in card:
            raise ValueError(f"policy card {path} lacks the field {key!r}")
        if not _is(card[key], kind):
            raise ValueError(f"policy card {path}: {key} must be {kind}, got {json.dumps(card[key])[:80]}")
    if card["algo"] not in ALGOS:
        raise ValueError(f"policy card {path}: algo must be one of {', '.join(ALGOS)}, got {card['algo']!r}")
    agent = card["agent"]
    if not all(isinstance(k, str) and _is(v, _NUMBER) for k, v in agent.items()):
        raise ValueError(f"policy card {path}: agent must map parameter names to finite numbers, "
                         f"got {json.dumps(agent)[:80]}")
    problem = check_policy_kwargs(card["hyperparameters"].get("policy_kwargs"), card["algo"])
    if problem is not None:
        raise ValueError(f"policy card {path}: {problem}")
    # in a policy folder (<env>/test-policy, <env>/train-agent-N) the card names the policy of its
    # file name: a pair swapped whole with another's is refused (an --init file is named freely)
    env_id = next((f.env_id for f in families() if f.short_name == path.parent.name), None)
    which = "test" if path.stem == "test-policy" else path.stem.removeprefix("train-agent-")
    named = env_id is not None and (which == "test" or which != path.stem)
    if named and (card["env_id"] != env_id or card["which"] != which):
        raise ValueError(f"policy card {path} is the card of {card['env_id']} policy {card['which']!r}, "
                         f"not of {env_id} policy {which!r} its name says; restore the pair or retrain "
                         f"it with `persim behaviour train`")
    return card


#: the largest policy.pth a policy zip may inflate to
MAX_POLICY_BYTES = 256 * 2**20


def load_weights(path: str | Path, env_id: str, algo: str, policy_kwargs: dict | None = None,
                 env: gym.Env | None = None, *, sha256: str, **model_kwargs: Any):
    """An SB3 ``MlpPolicy`` model of ``algo`` for ``env_id``'s spaces (or ``env``'s, e.g. a
    wrapper that changes the observation), built from the architecture given here, with the
    weights of the zip's ``policy.pth`` read by ``torch.load(weights_only=True)``. Unlike SB3's
    ``load`` it never unpickles the zip's ``data`` entry, so a crafted file cannot run code; a
    file whose weights do not fit the architecture is refused, and so is one whose bytes are not
    those its card recorded (``sha256``; checked on the bytes that are then loaded, so a file
    swapped after an earlier check is refused too)."""
    import zipfile

    import torch

    cls = _algo_class(algo)
    data = files.read_regular_file(path, "policy file")
    if _sha256(data) != sha256:
        raise ValueError(f"policy file {path} is not the one its card {Path(path).with_suffix('.json').name} "
                         f"records (its SHA-256 differs); restore the pair or retrain")
    if algo in ("dqn", "td3", "sac"):
        model_kwargs.setdefault("buffer_size", 1)  # acting needs no replay buffer
    env = env or gym.make(env_id)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            inflated = z.getinfo("policy.pth").file_size     # what it declares, before inflating
            if inflated > MAX_POLICY_BYTES:
                raise ValueError(f"policy.pth would inflate to {inflated / 2**20:,.0f} MiB, beyond "
                                 f"{MAX_POLICY_BYTES / 2**20:.0f} MiB (persim's policies are a few MiB)")
            state = files.load_weights(io.BytesIO(z.read("policy.pth")))
        if not (isinstance(state, dict) and all(isinstance(v, torch.Tensor) for v in state.values())):
            raise ValueError("policy.pth is not a state dict of tensors")
    except Exception as e:  # zipfile and torch raise several types
        raise ValueError(f"{path} holds no {algo} MlpPolicy weights for {env_id} "
                         f"({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})") from None
    _check_architecture_fits(path, policy_kwargs, env, state)
    try:   # an edited card's algo may not act in this env (SB3 asserts), its net_arch not build
        model = cls("MlpPolicy", env, policy_kwargs=policy_kwargs or None, device="cpu", verbose=0,
                    **model_kwargs)
        model.policy.load_state_dict(state)
        bad = next((k for k, v in state.items()
                    if v.is_floating_point() and not torch.isfinite(v).all()), None)
        if bad is not None:
            raise ValueError(f"weight {bad} holds non-finite values")
    except Exception as e:  # zipfile, torch and load_state_dict raise several types
        raise ValueError(f"{path} holds no {algo} MlpPolicy weights for {env_id} "
                         f"({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})") from None
    return model


def _check_architecture_fits(path: str | Path, policy_kwargs: dict | None, env: gym.Env, state: dict) -> None:
    """Refuse, before building it, an architecture with more weights than the zip holds: each of
    its ``net_arch`` networks (from the observation to one output, a lower bound of SB3's) must
    fit in the weights, so a card naming 16 layers of 4096 is not built (gigabytes) to be refused."""
    arch = (policy_kwargs or {}).get("net_arch") or []
    nets = list(arch.values()) if isinstance(arch, dict) else [arch]
    n_in = int(gym.spaces.flatdim(env.observation_space))
    least = sum(sum(a * b + b for a, b in zip([n_in, *net], [*net, 1])) for net in nets)
    held = sum(v.numel() for v in state.values())
    if least > held:
        raise ValueError(f"{path}: its card's architecture (net_arch {json.dumps(arch)[:60]}) has at least "
                         f"{least:,} weights, its policy.pth {held:,}; they do not belong together "
                         f"(restore the pair or retrain)")


def _algo_class(algo: str):
    import stable_baselines3 as sb3

    classes = dict(zip(ALGOS, (sb3.DQN, sb3.TD3, sb3.SAC, sb3.PPO)))
    if algo not in classes:
        raise ValueError(f"algo must be one of {', '.join(classes)}, got {algo!r}")
    return classes[algo]


def evaluate(model: Any, env_id: str, agent: Mapping[str, float], episodes: int, seed: int) -> np.ndarray:
    """Returns of ``episodes`` deterministic episodes of ``model`` on ``agent`` (``model=None``:
    uniform random actions)."""
    env = gym.make(env_id, **agent)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        rng = np.random.default_rng([seed, ep])
        total, done = 0.0, False
        while not done:
            action = (_uniform_action(env.action_space, rng) if model is None
                      else model.predict(obs, deterministic=True)[0])
            obs, r, term, trunc, _ = env.step(action)
            total += r
            done = term or trunc
        returns.append(total)
    return np.array(returns)


@dataclass
class PolicyCard:
    """What a trained policy is and how good it is on its own agent."""

    env_id: str
    which: str
    agent: dict[str, float]
    algo: str
    steps: int
    seed: int
    target: float
    train_seconds: float
    eval_episodes: int
    return_mean: float
    return_std: float
    init: str | None
    hyperparameters: dict[str, Any]
    policy_sha256: str
    """the SHA-256 of the zip beside the card: a zip swapped whole (its CRCs intact) is refused"""
    package_version: str = persim_gym.__version__


def train_policy(env_id: str, which: int | str, out: str | Path, seed: int = 0,
                 max_steps: int | None = None, init: str | Path | None = None,
                 progress: bool = True) -> PolicyCard:
    """Train the logging policy of policy-training agent ``which`` (or ``"test"``: the unseen test
    policy on the default agent) until it reaches the preset's target return.

    ``out`` is the policy file to write (:func:`policy_path` with a ``root`` names the usual one);
    ``init`` starts from another saved policy (fine-tuning). At every evaluation a checkpoint is
    kept beside ``out`` and a rerun resumes from it: weights, optimiser states, counters and the
    replay buffer, nothing pickled (:func:`_save_checkpoint`; an older persim's SB3 ``.ckpt.zip``
    or ``.ckpt.buffer.pkl`` is refused unread). The policy and its card are written atomically at
    the end and the checkpoint removed.
    """
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    fam = family(env_id)
    preset = PRESETS[fam.env_id]
    if init is not None and not Path(init).is_file():
        raise FileNotFoundError(f"--init {init}: no such policy file")
    try:
        init_card = read_card(Path(init).with_suffix(".json")) if init else None
    except ValueError:
        try:   # persim policy train's card (a policy trained in a learned simulator) lacks "which"
            simulated = "recipe" in files.read_json_file(Path(init).with_suffix(".json"), "policy card")
        except (OSError, ValueError, TypeError):
            simulated = False
        if simulated:
            raise ValueError(f"--init {init} is a policy trained in a learned simulator (persim policy "
                             f"train), not a behaviour policy; give a behaviour policy's zip") from None
        raise
    if init_card is not None and init_card.get("env_id") != fam.env_id:   # before torch's own words
        raise ValueError(f"--init {init}: its card records a policy of {init_card.get('env_id')!r}, not of "
                         f"{fam.env_id}; give a policy of {fam.env_id}")
    n = len(fam.policy_training_agents)
    if which != "test" and not (str(which).isdigit() and int(which) < n):
        raise ValueError(f"which must be 'test' or a policy-training agent index 0..{n - 1} of "
                         f"{fam.env_id}, got {which!r}")
    # distinct seeds per policy: the test policy shares its agent with a logging policy
    seed = seed + (1000 if which == "test" else int(which))
    agent = fam.defaults if which == "test" else dict(fam.policy_training_agents[int(which)])
    agent = {k: v for k, v in agent.items() if k in fam.covariates}
    target = preset.test_target if which == "test" else preset.pure_target
    out = Path(out)
    files.check_output_name(out, out.with_suffix(".json"))   # before the work, not after it
    run = {"env_id": fam.env_id, "which": str(which), "algo": preset.algo}
    # a checkpoint resumes only the training that wrote it: the same seed and starting weights
    settings = {"seed": seed,
                "init_sha256": _sha256(files.read_regular_file(init, "--init")) if init else None}
    state = _checkpoint_state(out, run, settings)
    budget = max_steps or preset.max_steps
    check_sb3_steps(preset.algo, preset.kwargs, 1, budget, settable=False)
    out.parent.mkdir(parents=True, exist_ok=True)   # after the checks: a refusal leaves no folder
    cls = _algo_class(preset.algo)
    env = gym.make(env_id, **agent)
    kwargs = dict(preset.kwargs)
    if preset.algo == "td3":
        from stable_baselines3.common.noise import NormalActionNoise

        kwargs["action_noise"] = NormalActionNoise(np.zeros(6), 0.1 * np.ones(6))
    if init and state is None:  # fine-tuning: the same architecture and settings, the init's weights
        model = load_weights(init, fam.env_id, preset.algo, kwargs.get("policy_kwargs"),
                             sha256=init_card["policy_sha256"],
                             **{k: v for k, v in kwargs.items() if k != "policy_kwargs"}, seed=seed)
        model.set_env(env)
    else:
        model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kwargs)
        if state is not None:
            _restore_checkpoint(model, out, state)

    class StopAtTarget(BaseCallback):
        def __init__(self, last_eval: int) -> None:
            super().__init__()
            self.last_eval = last_eval  # a resumed run keeps the evaluation grid of its first part

        def _on_step(self) -> bool:
            if self.num_timesteps - self.last_eval < preset.eval_every:
                return True
            self.last_eval = self.num_timesteps
            mean = float(evaluate(self.model, env_id, agent, 10, seed=10_000).mean())
            if progress:
                print(f"[{SHORT_NAMES[fam.env_id]} {which}] step {self.num_timesteps}: "
                      f"return {mean:.1f} (target {target:g})", flush=True)
            _save_checkpoint(self.model, out, {**run, **settings})
            return mean < target

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    quiet_logger(model).learn(total_timesteps=max(budget - model.num_timesteps, 1),
                              callback=StopAtTarget(model.num_timesteps), reset_num_timesteps=False,
                              progress_bar=False)
    seconds = time.perf_counter() - t0
    returns = evaluate(model, env_id, agent, 20, seed=20_000)
    deferred = files.DeferredSignals()   # the zip and its card replace an old pair together
    with contextlib.ExitStack() as stack:
        stack.callback(deferred.end)
        tmp = stack.enter_context(atomic_target(out))
        model.save(tmp)
        same_bytes_zip(tmp)
        card = PolicyCard(env_id=fam.env_id, which=str(which), agent=agent, algo=preset.algo,
                          steps=int(model.num_timesteps), seed=seed, target=target,
                          train_seconds=round(seconds, 1), eval_episodes=20,
                          return_mean=float(returns.mean()), return_std=float(returns.std()),
                          init=str(init) if init else None,
                          hyperparameters={k: v for k, v in preset.kwargs.items()},
                          policy_sha256=_sha256(files.read_regular_file(tmp, "policy file")))
        stack.enter_context(atomic_target(out.with_suffix(".json"))).write_text(
            files.json_text(asdict(card), indent=2))
        deferred.begin()
    _remove_checkpoint(out)
    return card


#: version of the checkpoint's JSON state
CHECKPOINT_FORMAT = 2   # 2: the state records its files' SHA-256
#: SB3 model attributes a checkpoint keeps besides its tensors (JSON numbers)
_COUNTERS = ("num_timesteps", "_n_updates", "_episode_num", "_n_calls", "_current_progress_remaining",
             "exploration_rate")
#: the replay buffer arrays a checkpoint keeps (their filled rows)
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
#: checkpoints of older persims: SB3 zips and pickles, never read
_OLD_CHECKPOINTS = (".ckpt.zip", ".ckpt.buffer.pkl")


def _state_file(out: Path) -> Path:
    return out.with_name(f"{out.stem}.ckpt.json")


def _checkpoint_files(out: Path, steps: int) -> tuple[Path, Path]:
    """The weights (``.pt``) and replay buffer (``.npz``) files of the checkpoint at ``steps``."""
    return (out.with_name(f"{out.stem}.ckpt-{steps}.pt"),
            out.with_name(f"{out.stem}.ckpt-{steps}.buffer.npz"))


def _save_checkpoint(model: Any, out: Path, run: dict[str, str]) -> None:
    """Keep ``model``'s training state beside ``out``, nothing of it pickled: its state dicts
    (``get_parameters()``) and torch variables (SAC's entropy coefficient) by ``torch.save``, the
    filled rows of its replay buffer (off-policy algorithms; SB3 calls back before storing the
    step's own transition, which is so left out, as SB3's buffer pickle did) in a ``.npz`` and last,
    the JSON state (``run``, the step and the counters) that names them by their step. Files are
    written whole, so a kill at any point leaves the previous checkpoint readable; its files are
    removed once the new one is complete; the same model gives the same bytes."""
    from stable_baselines3.common.save_util import recursive_getattr

    steps = int(model.num_timesteps)
    weights, buffer = _checkpoint_files(out, steps)
    data = torch_bytes({"parameters": model.get_parameters(),   # no temporary name inside
                        "variables": {name: recursive_getattr(model, name).detach()
                                      for name in model._get_torch_save_params()[1]}})
    with atomic_target(weights) as tmp:
        tmp.write_bytes(data)
    state: dict[str, Any] = {"format": CHECKPOINT_FORMAT, **run, "sha256": {"weights": _sha256(data)}}
    for k in _COUNTERS:
        if hasattr(model, k):
            v = getattr(model, k)
            state[k] = int(v) if isinstance(v, (int, np.integer)) else float(v)
    rb = getattr(model, "replay_buffer", None)
    if rb is not None:
        n = rb.buffer_size if rb.full else rb.pos
        rows = io.BytesIO()
        np.savez(rows, **{k: getattr(rb, k)[:n] for k in _BUFFER_ARRAYS
                          if isinstance(getattr(rb, k, None), np.ndarray)})
        with atomic_target(buffer) as tmp:
            tmp.write_bytes(rows.getvalue())
        state["buffer"] = {"pos": int(rb.pos), "full": bool(rb.full)}
        state["sha256"]["buffer"] = _sha256(rows.getvalue())
    write_json_atomic(_state_file(out), state, indent=2)
    _remove_checkpoint(out, keep=(weights, buffer))


def _checkpoint_state(out: Path, run: dict[str, str], settings: dict[str, Any]) -> dict[str, Any] | None:
    """The JSON state of the checkpoint beside ``out`` (``None``: none there). A checkpoint of
    an older persim (an SB3 zip or pickled buffer) is refused, as is a damaged or foreign one, or
    one a training of other ``settings`` (seed, starting weights) wrote."""
    for old in (out.with_name(out.stem + suffix) for suffix in _OLD_CHECKPOINTS):
        if old.exists():
            raise ValueError(f"{old} is a training checkpoint of an older persim and is not read: "
                             f"loading it would unpickle it, which can run code; delete it to train "
                             f"from the start")
    file = _state_file(out)
    if not file.exists():
        return None
    try:
        state = read_json_file(file, "training state")
        ok = (isinstance(state, dict) and state.get("format") == CHECKPOINT_FORMAT
              and all(state.get(k) == v for k, v in run.items())
              and isinstance(state.get("num_timesteps"), int))
    except (OSError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{file} is damaged or not a training checkpoint of {run['env_id']} "
                         f"{run['which']} ({run['algo']}); delete it to train from the start")
    other = {k: state.get(k) for k, v in settings.items() if state.get(k) != v}
    if other:
        raise ValueError(f"{file} is the checkpoint of a training with other settings "
                         f"({', '.join(f'{k} {v!r:.20}' for k, v in other.items())}; this one has "
                         f"{', '.join(f'{k} {settings[k]!r:.20}' for k in other)}); rerun with its "
                         f"settings, or delete it to train from the start")
    return state


def _restore_checkpoint(model: Any, out: Path, state: dict[str, Any]) -> None:
    """Put the checkpoint that ``state`` names into the freshly built ``model``: tensors read by
    ``torch.load(weights_only=True)``, the replay buffer's rows by ``np.load(allow_pickle=False)``,
    each checked against the model's shapes; nothing in the files is executed."""
    import torch
    from stable_baselines3.common.save_util import recursive_getattr

    weights, buffer = _checkpoint_files(out, state["num_timesteps"])
    try:
        saved = files.load_weights(io.BytesIO(_intact(weights, state, "weights")))
        if not all(bool(torch.isfinite(v).all()) for sd in saved["parameters"].values()
                   for v in sd.values() if torch.is_tensor(v) and v.is_floating_point()):
            raise ValueError("non-finite weights")
        model.set_parameters(saved["parameters"], exact_match=True, device="cpu")
        for name in model._get_torch_save_params()[1]:
            _copy_into(recursive_getattr(model, name).data, saved["variables"][name])
        rb = getattr(model, "replay_buffer", None)
        if rb is not None and "buffer" in state:
            pos, full = int(state["buffer"]["pos"]), bool(state["buffer"]["full"])
            n = rb.buffer_size if full else pos
            with np.load(io.BytesIO(_intact(buffer, state, "buffer")), allow_pickle=False) as z:
                for k in _BUFFER_ARRAYS:
                    if isinstance(getattr(rb, k, None), np.ndarray):
                        _copy_into(getattr(rb, k)[:n], z[k])
            rb.pos, rb.full = pos, full
        for k in _COUNTERS:
            if k in state and hasattr(model, k):
                if isinstance(state[k], bool) or not isinstance(state[k], (int, float)):
                    raise TypeError(f"{k} is not a number")
                setattr(model, k, state[k])
    except Exception as e:  # torch, numpy, SB3 and the shape checks raise several types
        raise ValueError(f"{_state_file(out)}: its checkpoint files are missing, damaged or do not fit "
                         f"the model ({type(e).__name__}); delete them to train from the start") from None


def quiet_logger(model: Any) -> Any:
    """Give ``model`` a logger with no outputs: SB3's own default for ``verbose=0`` creates an empty
    ``SB3-<time>`` folder in the system's temporary directory at every ``learn``."""
    from stable_baselines3.common.logger import Logger
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def check_sb3_steps(algo: str, hp: Mapping[str, Any], n_envs: int, steps: int, settable: bool = True) -> None:
    """What SB3 would make of ``--steps``, said before the work: it collects whole rollouts
    (PPO's ``n_steps``, an off-policy ``train_freq`` in steps, times ``n_envs``), so more than
    asked is a warning; an off-policy algorithm makes no update before ``learning_starts``, so no
    update at all is refused (the policy written would be the untrained network). ``settable``:
    the command takes ``--set`` (behaviour policies' settings are their preset's)."""
    import inspect
    import warnings

    default = inspect.signature(_algo_class(algo)).parameters
    if algo == "ppo":
        rollout = hp.get("n_steps", default["n_steps"].default)
    else:
        starts = hp.get("learning_starts", default["learning_starts"].default)
        if steps <= starts:
            raise ValueError(f"--steps {steps} ends before {algo.upper()}'s learning_starts {starts}: "
                             f"no gradient update would be made, and the policy written would be the "
                             f"untrained network; give --steps above {starts}"
                             + (" or --set learning_starts=..." if settable else ""))
        freq = hp.get("train_freq", default["train_freq"].default)
        rollout = freq if isinstance(freq, int) else freq[0] if tuple(freq)[1:] == ("step",) else 1
    rollout *= n_envs
    if steps % rollout:
        what = "n_steps" if algo == "ppo" else "train_freq"
        warnings.warn(f"--steps {steps} is not a whole number of {algo.upper()} rollouts ({what} x n_envs "
                      f"= {rollout:,} steps): SB3 trains {-(-steps // rollout) * rollout:,}", stacklevel=3)


def same_bytes_zip(path: Path) -> None:
    """Rewrite SB3's saved ``path`` so that the same policy gives the same bytes: every member
    dated 1980-01-01 (SB3 dates some with the wall clock), the ``data`` member's ``start_time``
    zeroed, its episode-info buffers (wall-clock times) left out and the object addresses in its
    descriptive reprs (``<function f at 0x7f..>``) blanked; tensors, settings and the serialised
    classes stay as they are, so ``PPO.load`` reads it."""
    import re
    import zipfile

    with zipfile.ZipFile(path) as z:
        members = [(info, z.read(info.filename)) for info in z.infolist()]
    with zipfile.ZipFile(path, "w") as z:
        for info, data in members:
            if info.filename == "data":
                fields = json.loads(data)
                if "start_time" in fields:
                    fields["start_time"] = 0
                for name in ("ep_info_buffer", "ep_success_buffer"):   # episodes' wall-clock times
                    fields.pop(name, None)                            # (a loaded model starts anew)
                data = re.sub(r" at 0x[0-9a-f]+>", " at 0x0>", json.dumps(fields, indent=4)).encode()
            z.writestr(zipfile.ZipInfo(info.filename, date_time=(1980, 1, 1, 0, 0, 0)), data,
                       compress_type=info.compress_type)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _intact(path: Path, state: dict[str, Any], which: str) -> bytes:
    """``path``'s bytes, when their SHA-256 is the one the JSON state records for ``which``."""
    data = files.read_regular_file(path, "training checkpoint", max_bytes=2**40)
    if _sha256(data) != state["sha256"][which]:
        raise ValueError(f"{path} was changed after it was written")
    return data


def _copy_into(target: Any, value: Any) -> None:
    """``target[...] = value`` (numpy or torch) for a ``value`` of exactly ``target``'s shape."""
    if tuple(target.shape) != tuple(value.shape):
        raise ValueError(f"shape {tuple(value.shape)}, expected {tuple(target.shape)}")
    target[...] = value


def _remove_checkpoint(out: Path, keep: tuple[Path, ...] = ()) -> None:
    """Remove the checkpoint files beside ``out`` except ``keep`` (and then its JSON state)."""
    import glob

    for f in out.parent.glob(f"{glob.escape(out.stem)}.ckpt-*"):
        if f not in keep:
            f.unlink(missing_ok=True)
    if not keep:
        _state_file(out).unlink(missing_ok=True)


class BehaviourPolicy:
    """Acts for one unit of a dataset: ``policy(obs, rng) -> action``."""

    def __init__(self, env_id: str, name: str, agent: Mapping[str, float],
                 models: dict[int, Any] | None = None):
        if name not in POLICY_NAMES:
            raise ValueError(f"policy must be one of {', '.join(POLICY_NAMES)}, got {name!r}")
        fam = family(env_id)
        self.name, self.epsilon = name, _EPSILON[name]
        self.action_space = gym.make(env_id).action_space
        self.source: int | None = None
        self.model = None
        if name != "random":
            self.source = fam.nearest(agent, fam.policy_training_agents)
            models = {} if models is None else models
            if self.source not in models:
                models[self.source] = load_policy(env_id, self.source)
            self.model = models[self.source]

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> Any:
        if self.model is None or rng.random() < self.epsilon:
            return _uniform_action(self.action_space, rng)
        action, _ = self.model.predict(obs, deterministic=True)
        return action


def _uniform_action(space: gym.Space, rng: np.random.Generator) -> Any:
    if isinstance(space, gym.spaces.Discrete):
        return np.int64(rng.integers(space.n))
    return rng.uniform(space.low, space.high).astype(space.dtype)


PolicyFn = Callable[[np.ndarray, np.random.Generator], Any]
