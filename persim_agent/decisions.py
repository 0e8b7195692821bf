"""Decisions for one agent: MPC in its learned simulator, MPC with its true env, or an SB3 policy
trained only inside ``PersonalizedSim-v0``; and their return on the real env (Tables 9-11)."""

from __future__ import annotations

import dataclasses
import json
import time
import uuid
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import persim_gym
from persim_agent.planning import (PLANNER_SETTINGS, ICEMSettings, MPCAgent, PlannerSettings,
                                   RandomShootingSettings, TrueEnvEvaluator, plan_together,
                                   planner_settings, policy_guide)
from persim_agent.sim_env import check_disagreement_used
from persim_agent.simulator import PersonalizedSimulator
from persim_core import paper
from persim_core.backend import forget, resolve_backend, run_tasks, worker_cached
from persim_core.files import check_memory, env_bytes, read_json_file
from persim_gym.policies import _algo_class

PLANNERS = ("mpc", "true-mpc", "sb3")


def default_shaping(env_id: str) -> Callable | None:
    """The published planners' shaping, the family's ``planning_bonus`` (MountainCar: the highest
    position reached; none elsewhere)."""
    return persim_gym.family(env_id).planning_bonus


@dataclass(frozen=True)
class RewardSettings:
    """How ``persim eval reward`` (and :func:`evaluate_reward`) decides and scores: one object from
    the flags to the result file, which records it whole (:meth:`record`)."""

    planner: str = "mpc"
    """mpc: plan in the learned simulator; true-mpc: plan with the real env; sb3: act with a policy file"""
    plan: PlannerSettings | None = None
    """the planner's settings (default: the paper's: random shooting 1000 x 50, or CEM 200 x 30)"""
    episodes: int = 20
    """real episodes per unit"""
    seed: int = 0
    """seeds episode (seed, unit, episode)'s env reset and planner"""
    lockstep: int = 1
    """planner mpc: this many episodes side by side per task, each step's decisions in one batch"""
    bf16: bool = False
    """run the simulator's networks in bfloat16 while planning (faster on AMX CPUs and GPUs only)"""
    uncertainty_penalty: float = 0.0
    """planner mpc: score each planned step's reward minus this x the members' disagreement"""
    policy_file: str | None = None
    """planner sb3's policy: a directory or .zip from persim policy train (only its weights are read)"""
    guide_policy_file: str | None = None
    """planner mpc, icem: a policy file whose actions rolled out in the model seed each decision"""
    trust_policy_file: bool = False
    """let stable-baselines3 load a policy zip without a card (its loader unpickles it: can run code)"""

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"planner must be one of {', '.join(PLANNERS)}, got {self.planner!r}")
        for name in ("episodes", "lockstep"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        p = self.uncertainty_penalty
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not np.isfinite(p) or p < 0:
            raise ValueError(f"uncertainty_penalty must be a finite number >= 0, got {p!r}")
        if p and self.planner != "mpc":
            raise ValueError(f"uncertainty_penalty applies to planning in the learned simulator "
                             f"(planner 'mpc'), not {self.planner!r}; got {p}")
        if self.bf16 and self.planner != "mpc":
            raise ValueError(f"bf16 runs the learned simulator's networks; planner {self.planner!r} "
                             f"has none to run and would ignore it")
        if self.lockstep > 1 and self.planner != "mpc":
            raise ValueError(f"lockstep plans episodes together in the learned simulator (planner "
                             f"'mpc'), not with planner {self.planner!r}; use lockstep 1")
        if self.planner == "sb3" and not self.policy_file:
            raise ValueError("planner 'sb3' needs a policy file (from `persim policy train`)")
        if self.planner != "sb3" and (self.policy_file or self.trust_policy_file):
            raise ValueError(f"policy_file and trust_policy_file (--policy-file, --trust-policy-file) are "
                             f"read by planner sb3 only; planner "
                             f"{self.planner!r} plans its own actions and would ignore them")
        if self.guide_policy_file and (self.planner != "mpc" or self.lockstep > 1):
            raise ValueError(f"guide_policy_file (--guide-policy-file) guides planner mpc one episode at "
                             f"a time; got planner "
                             f"{self.planner!r}, lockstep {self.lockstep}")
        if self.guide_policy_file and self.plan is not None and not isinstance(self.plan, ICEMSettings):
            raise ValueError(f"guide_policy_file (--guide-policy-file) seeds iCEM's search; the planner "
                             f"is {self.plan.name}")
        if self.plan is not None and not isinstance(self.plan, tuple(PLANNER_SETTINGS.values())):
            kinds = ", ".join(c.__name__ for c in PLANNER_SETTINGS.values())
            raise ValueError(f"plan must be planner settings ({kinds}), got {type(self.plan).__name__}")

    def for_model(self, sim: PersonalizedSimulator) -> "RewardSettings":
        """These settings with ``plan`` filled in for the model's action space (refused where it
        does not fit: CEM for discrete actions, random shooting for box actions)."""
        discrete = sim.num_actions is not None
        plan = self.plan or planner_settings(discrete)
        if discrete != isinstance(plan, RandomShootingSettings):
            raise ValueError(f"{sim.env_id} has {'discrete' if discrete else 'box'} actions, planned "
                             f"by {'random-shooting' if discrete else 'cem or icem'}, not {plan.name}")
        check_disagreement_used(sim.members, self.uncertainty_penalty)
        if self.lockstep > 1 and sim.context_steps:
            raise ValueError(f"lockstep plans episodes together in a PerSim or pooled simulator, "
                             f"not a {sim.kind} model; use lockstep 1")
        return dataclasses.replace(self, plan=plan)

    def record(self) -> dict[str, Any]:
        """Every setting, for result files: the fields, the optimizer's name and its sequences
        scored per decision."""
        out = dataclasses.asdict(self)
        if self.plan is not None:
            out["optimizer"] = self.plan.name
            out["sequences_per_step"] = self.plan.sequences_per_step
        return out


#: what one (unit, episode) task and its result keep in memory until the run ends (a low estimate)
BYTES_PER_EPISODE = 512


def _check_reward_memory(sim: PersonalizedSimulator, settings: RewardSettings, units: Sequence[int]) -> None:
    """Refuse ``episodes`` or the planner's candidates before anything is allocated when the
    machine could not hold them: the task list, and per planned step the population's action
    sequences and predicted states over the horizon (float32, every member, about four copies;
    ``true-mpc``: float64 and one real env per candidate), ``lockstep`` episodes at once."""
    check_memory("episodes", f"{settings.episodes} ({len(units)} units)",
                 len(units) * settings.episodes * BYTES_PER_EPISODE)
    if settings.planner == "sb3":
        return
    plan = settings.plan
    a = 1 if sim.num_actions is not None else int(np.prod(gym.make(sim.env_id).action_space.shape))
    d = sim.state_dim
    if settings.planner == "true-mpc":
        one_env = env_bytes(persim_gym.family(sim.env_id).entry_point, d)
        need = plan.max_sequences * (plan.horizon * (a + 4 * d) * 8 + one_env)
        check_memory("candidates", plan.candidates, need, label=_plan_size(plan))
        return
    together = min(settings.lockstep, len(units) * settings.episodes)   # no more than there are
    need = together * plan.max_sequences * plan.horizon * (a + 4 * sim.members * d) * 4
    if together > 1:
        check_memory("lockstep", f"{settings.lockstep} ({together} episodes planned together, "
                     f"candidates {plan.candidates}, horizon {plan.horizon})", need)
    else:
        check_memory("candidates", plan.candidates, need, label=_plan_size(plan))


def _warn_long_horizon(sim: PersonalizedSimulator, settings: RewardSettings) -> None:
    """A plan longer than a whole episode is allowed (its tail lies past the episode's end) but costs
    work in proportion to its length: said once, after every refusal."""
    steps = persim_gym.family(sim.env_id).max_episode_steps
    if settings.planner != "sb3" and settings.plan.horizon > steps:
        warnings.warn(f"--horizon {settings.plan.horizon} is longer than {sim.env_id}'s episodes "
                      f"({steps} steps): every plan looks past the episode's end, at "
                      f"{settings.plan.horizon / steps:.3g}x the work of a {steps}-step horizon")


def _plan_size(plan: Any) -> str:
    """The two flags that size a plan, as given (either may be the one to lower)."""
    return f"--candidates {plan.candidates} with --horizon {plan.horizon}"


def make_actor(sim: PersonalizedSimulator, unit: int, settings: RewardSettings
               ) -> tuple[Callable[[np.ndarray, np.ndarray], Any], Callable[[], None]]:
    """``(act(obs, state), reset())`` for one unit with the decision maker of ``settings``."""
    settings = settings.for_model(sim)
    if settings.planner == "sb3":
        policy_file = settings.policy_file
        if not Path(policy_file).exists():
            raise FileNotFoundError(f"policy file {policy_file!r} does not exist")
        card = _card_of(policy_file)
        if card and settings.trust_policy_file:
            raise ValueError(f"trust_policy_file (--trust-policy-file) is for a bare SB3 zip; "
                             f"{policy_file} has a card, so only its weights are read: drop the flag")
        from persim_agent.policy_training import policy_actor, trained_in_simulator

        if card.get("recipe") or (card and trained_in_simulator(policy_file)):
            # written by persim policy train: its observations and settings, its card checked whole

            act = policy_actor(policy_file, card, sim, unit)
            return (lambda obs, state: act(obs)), (lambda seed=None: None)
        model = _load_sb3(policy_file, sim.env_id, settings.trust_policy_file)
        return (lambda obs, state: model.predict(obs, deterministic=True)[0]), (lambda seed=None: None)
    plan = settings.plan.build(settings.seed)
    guide = None
    if settings.guide_policy_file:
        from persim_agent.policy_training import policy_actor, trained_in_simulator

        card = _card_of(settings.guide_policy_file)
        if not card:   # (a zip of persim policy train alone: its card was not copied with it)
            raise ValueError(f"guide_policy_file {settings.guide_policy_file} has no card "
                             f"{Path(settings.guide_policy_file).with_suffix('.json').name} beside it; "
                             f"persim policy train writes the zip and its card together")
        if not card.get("recipe") and not trained_in_simulator(settings.guide_policy_file):
            raise ValueError(f"guide_policy_file {settings.guide_policy_file} has no card from "
                             f"persim policy train beside it")
        guide = policy_guide(sim, unit, policy_actor(settings.guide_policy_file, card, sim, unit),
                             settings.plan.horizon)
    if settings.planner == "true-mpc":
        agent = MPCAgent(TrueEnvEvaluator(sim.env_id, sim.units[unit], settings.plan.max_sequences,
                                          default_shaping(sim.env_id)), planner=plan)
    else:
        agent = MPCAgent(sim, unit, plan, guide=guide, shaping=default_shaping(sim.env_id),
                         bf16=settings.bf16, uncertainty_penalty=settings.uncertainty_penalty)
    return agent.act, agent.reset


def _card_of(path: str | Path) -> dict[str, Any]:
    """The JSON card beside a policy file ({} where there is none); a card that is there but
    cannot be read, or is no JSON object, is a ValueError naming it (never read as no card, which
    would send the policy to SB3's unpickling loader)."""
    card = Path(path).with_suffix(".json")
    if not card.exists() and not card.is_symlink():
        return {}
    try:
        c = read_json_file(card, "policy card")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"policy card {card} cannot be read as JSON ({type(e).__name__})") from None
    if not isinstance(c, dict):
        raise ValueError(f"policy card {card} is not a JSON object")
    return c


def _load_sb3(path: str | Path, env_id: str, trust: bool = False):
    """An SB3 policy file for ``env_id``. With a card beside it (written by
    :func:`persim_agent.policy_training.train_in_simulator`, naming the algorithm) only its weights are read
    (:func:`persim_gym.policies.load_weights`: nothing in the file is executed). A bare SB3 zip
    is loaded by SB3 itself, which unpickles its ``data`` entry and so can run code: only with
    ``trust=True`` (``--trust-policy-file``), and with a warning."""
    import warnings

    from persim_gym.policies import load_weights

    card = Path(path).with_suffix(".json")
    if card.exists():
        from persim_gym.policies import ALGOS, check_policy_kwargs

        c = _card_of(path)
        # a behaviour policy's card (persim behaviour train) keeps them among its hyperparameters
        hp = c.get("hyperparameters") if isinstance(c.get("hyperparameters"), dict) else {}
        kwargs = c["policy_kwargs"] if "policy_kwargs" in c else hp.get("policy_kwargs")
        algo = c.get("algo") if c.get("algo") in ALGOS else None
        problem = check_policy_kwargs(kwargs, algo) if kwargs is not None else None
        if not isinstance(c.get("algo"), str) or not isinstance(c.get("policy_sha256"), str) or problem:
            raise ValueError(f"{card} is not a policy card naming an algorithm ('algo'), its zip's "
                             f"SHA-256 ('policy_sha256') and sound "
                             f"policy_kwargs{f' ({problem})' if problem else ''}")
        if "env_id" in c and c["env_id"] != env_id:
            raise ValueError(f"policy {path} was trained for {str(c['env_id'])[:80]!r} (its card "
                             f"{card.name}), not for the model's {env_id}")
        return load_weights(path, env_id, c["algo"], kwargs, sha256=c["policy_sha256"])
    if not trust:
        raise ValueError(f"{path} has no card {card.name} naming its algorithm, so only SB3's own "
                         f"loader could read it, and that unpickles the file's 'data' entry, which "
                         f"can run code; pass --trust-policy-file to load it anyway, only if you "
                         f"trust where it came from")
    from stable_baselines3.common.save_util import load_from_zip_file

    warnings.warn(f"loading {path} with stable-baselines3, which runs any code its pickled 'data' "
                  f"holds (--trust-policy-file)", stacklevel=2)
    try:
        data, _, _ = load_from_zip_file(path, device="cpu")
        algo = data["policy_class"].__module__.split(".")[1]   # stable_baselines3.<algo>.policies
        return _algo_class(algo).load(path, device="cpu")
    except Exception as e:
        raise ValueError(f"{path} is not a loadable stable-baselines3 policy ({type(e).__name__})") from None


@dataclass
class UnitReward:
    unit: int
    params: dict[str, float]
    returns: list[float]
    seconds_per_action: float

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))


def evaluate_reward(sim: PersonalizedSimulator, settings: RewardSettings | None = None,
                    units: Sequence[int] | None = None, progress: bool = True,
                    backend: str | None = None, address: str | None = None) -> list[UnitReward]:
    """Return of ``settings.episodes`` real episodes per unit (default: units 0-4, the test
    agents) with the decision maker of ``settings`` (default: :class:`RewardSettings`'). Every
    episode is one task seeded by (seed, unit, episode) alone, so ``backend="ray"`` (episodes
    spread over a Ray cluster, :mod:`persim_core.backend`) gives the same returns as serial.
    ``lockstep`` > 1 (planner ``"mpc"``): that many episodes, of any units, run side by side in
    one task, their decisions planned together (:func:`~persim_agent.planning.plan_together`):
    the same planners and seeds at a fraction of the compute (returns equal to serial ones up to
    the batched matmuls' rounding, see ``plan_together``); ``seconds_per_action`` is then the
    batch's time shared among its episodes' steps."""
    settings = (settings or RewardSettings()).for_model(sim)
    units = list(range(5)) if units is None else list(units)
    sim.check_units(units)
    _check_reward_memory(sim, settings, units)
    backend, address = resolve_backend(backend, address)
    shared = {"sim": sim if backend == "serial" else sim.to_bytes(), "token": uuid.uuid4().hex,
              "settings": settings, "progress": progress and backend == "serial"}
    _actor(shared, sim, units[0])  # bad settings fail here, before any task starts
    _warn_long_horizon(sim, settings)
    tasks = [(u, ep) for u in units for ep in range(settings.episodes)]
    try:
        if settings.lockstep == 1:
            res = run_tasks(_reward_episode, tasks, shared, backend, address,
                            desc=f"{settings.planner} episodes", progress=progress)
        else:
            n = settings.lockstep
            chunks = [(tuple(tasks[i:i + n]),) for i in range(0, len(tasks), n)]
            res = [r for part in run_tasks(_reward_lockstep, chunks, shared, backend, address,
                                           desc=f"{settings.planner} episode batches", progress=progress)
                   for r in part]
    finally:
        forget(shared["token"])
    out = []
    for u in units:
        mine = [r for (tu, _), r in zip(tasks, res) if tu == u]
        steps = sum(r[1] for r in mine)
        out.append(UnitReward(u, sim.units[u], [r[0] for r in mine],
                              sum(r[2] for r in mine) / max(steps, 1)))
    return out


def _actor(shared: dict[str, Any], sim: PersonalizedSimulator, unit: int):
    return worker_cached(("actor", shared["token"], unit), lambda: make_actor(sim, unit, shared["settings"]))


def _shared_sim(shared: dict[str, Any]) -> PersonalizedSimulator:
    sim = shared["sim"]
    if not isinstance(sim, PersonalizedSimulator):  # bytes on a Ray worker
        sim = worker_cached(("sim", shared["token"]),
                            lambda: PersonalizedSimulator.from_bytes(shared["sim"]))
    return sim


def _reward_episode(shared: dict[str, Any], unit: int, episode: int) -> tuple[float, int, float]:
    """One real episode of ``unit`` -> (return, steps, seconds); the actor (planner, its
    simulator or policy) is built once per worker and re-seeded from (seed, unit, episode)."""
    sim = _shared_sim(shared)
    seed = shared["settings"].seed
    act, reset = _actor(shared, sim, unit)
    env = worker_cached(("env", shared["token"], unit), lambda: gym.make(sim.env_id, **sim.units[unit]))
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed + 1000 * unit + episode)
    reset([seed, unit, episode])
    total, steps, done = 0.0, 0, False
    while not done:
        obs, r, term, trunc, _ = env.step(act(obs, env.unwrapped.get_state()))
        total += r
        steps += 1
        done = term or trunc
    return total, steps, time.perf_counter() - t0


def _reward_lockstep(shared: dict[str, Any], chunk: tuple[tuple[int, int], ...]
                     ) -> list[tuple[float, int, float]]:
    """The real episodes ``chunk`` ((unit, episode) pairs) side by side, each with its own planner
    seeded from (seed, unit, episode) as :func:`_reward_episode`'s, all decisions of a step planned
    together -> (return, steps, seconds) per episode (seconds: the batch's, shared by steps)."""
    from tqdm.auto import tqdm

    sim, settings = _shared_sim(shared), shared["settings"]
    seed = settings.seed
    # one evaluator with MPCAgent's settings for every episode; a planner per episode
    agent = worker_cached(("lockstep", shared["token"]), lambda: MPCAgent(
        sim, chunk[0][0], settings.plan.build(seed), shaping=default_shaping(sim.env_id),
        bf16=settings.bf16, uncertainty_penalty=settings.uncertainty_penalty))
    planners, envs, obs = [], [], []
    for unit, episode in chunk:
        plan = settings.plan.build(seed)
        plan.rng = np.random.default_rng([seed, unit, episode])   # as MPCAgent.reset seeds it
        planners.append(plan)
        envs.append(gym.make(sim.env_id, **sim.units[unit]))
        obs.append(envs[-1].reset(seed=seed + 1000 * unit + episode)[0])
    total, steps = np.zeros(len(chunk)), np.zeros(len(chunk), dtype=int)
    active = list(range(len(chunk)))
    t0 = time.perf_counter()
    with tqdm(total=persim_gym.family(sim.env_id).max_episode_steps, desc=f"{len(chunk)} episodes "
              f"in lockstep", disable=not shared["progress"], leave=False) as bar:
        while active:
            agent.evaluator.set_starts(np.stack([obs[i] for i in active]), [chunk[i][0] for i in active])
            actions = plan_together([planners[i] for i in active], agent.evaluator)
            ended = set()
            for i, a in zip(active, actions):
                obs[i], r, term, trunc, _ = envs[i].step(a)
                total[i] += r
                steps[i] += 1
                if term or trunc:
                    ended.add(i)
            active = [i for i in active if i not in ended]
            bar.update()
    seconds = time.perf_counter() - t0
    return [(float(total[i]), int(steps[i]), seconds * steps[i] / steps.sum()) for i in range(len(chunk))]


def paper_reward(env_id: str, dataset_policy: str | None, params: dict[str, float],
                 kind: str = "persim") -> tuple[dict | None, dict | None]:
    """(the method of model ``kind``, True env + MPC) cells of Tables 9-11 when ``params`` is a
    published test agent (``kind``: see ``persim_core.paper.METHODS``)."""
    i = paper.test_agent_index(env_id, params, dict(persim_gym.family(env_id).defaults))
    if i is None:
        return None, None
    method = paper.lookup("reward", env_id, dataset_policy or "", paper.METHODS.get(kind, ""))
    true_env = paper.lookup("true_env_mpc", env_id)
    return (method[i] if method else None), (true_env[i] if true_env else None)
