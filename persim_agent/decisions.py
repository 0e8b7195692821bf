"""Decisions for one agent: MPC in its learned simulator, MPC with its true env, or an SB3 policy
trained only inside ``PersonalizedSim-v0``; and their return on the real env (Tables 9-11)."""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import persim_gym
from persim_agent.planning import CEM, ICEM, MPCAgent, RandomShooting, TrueEnvEvaluator, plan_together
from persim_agent.simulator import PersonalizedSimulator
from persim_core import paper
from persim_core.backend import forget, resolve_backend, run_tasks, worker_cached
from persim_core.files import check_memory, env_bytes
from persim_gym.policies import _algo_class

PLANNERS = ("mpc", "true-mpc", "sb3")


def default_shaping(env_id: str) -> Callable | None:
    """The published planners' shaping, the family's ``planning_bonus`` (MountainCar: the highest
    position reached; none elsewhere)."""
    return persim_gym.family(env_id).planning_bonus


OPTIMIZERS = {"random-shooting": RandomShooting, "cem": CEM, "icem": ICEM}


def make_planner(discrete: bool, seed: int = 0, optimizer: str | None = None,
                 **budget: Any) -> RandomShooting | CEM | ICEM:
    """The planner for the action space, with any budget field overridden (``None`` values
    ignored): discrete actions get RandomShooting(num_sequences, horizon); box actions
    ``optimizer`` ``"cem"`` (default: the paper's CEM(num_candidates, horizon, num_elites,
    iterations, ...)) or ``"icem"`` (:class:`ICEM`, its authors' HalfCheetah settings)."""
    if discrete:
        if optimizer not in (None, "random-shooting"):
            raise ValueError(f"discrete actions are planned by random shooting; --optimizer "
                             f"{optimizer!r} applies to box actions only")
        cls = RandomShooting
    else:
        optimizer = optimizer or "cem"
        if optimizer not in ("cem", "icem"):
            raise ValueError(f"optimizer must be 'cem' or 'icem' for box actions, got {optimizer!r}")
        cls = OPTIMIZERS[optimizer]
    budget = {k: v for k, v in budget.items() if v is not None}
    if cls is CEM and "num_candidates" in budget and "num_elites" not in budget:
        budget["num_elites"] = max(1, budget["num_candidates"] // 4)  # the paper's 50 of 200
    if discrete and "iterations" in budget:
        raise ValueError("--iterations applies to CEM/iCEM (box actions); random shooting has "
                         "a single round")
    unknown = set(budget) - set(cls.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} setting(s) {sorted(unknown)}; known: "
                         f"{', '.join(f for f in cls.__dataclass_fields__ if f != 'seed')}")
    for k, v in budget.items():
        if k in ("num_sequences", "num_candidates", "horizon", "num_elites", "iterations") and (
                isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"{k} must be a positive integer, got {v!r}")
    return cls(seed=seed, **budget)


def planner_budget(discrete: bool, candidates: int | None = None, horizon: int | None = None,
                   iterations: int | None = None, elites: int | None = None,
                   optimizer: str | None = None, beta: float | None = None,
                   decay: float | None = None) -> dict[str, Any]:
    """:func:`make_planner`'s overrides from the command lines' flags (``None``: the default),
    named for the action space: ``candidates`` are random-shooting sequences for discrete
    actions, CEM/iCEM samples for box actions; flags the space's planner lacks are refused."""
    if discrete:
        for flag, v in (("--iterations", iterations), ("--elites", elites), ("--beta", beta),
                        ("--decay", decay)):
            if v is not None:
                raise ValueError(f"{flag} applies to CEM/iCEM (box actions); discrete actions are "
                                 f"planned by random shooting, got {flag} {v}")
        budget = {"num_sequences": candidates, "horizon": horizon, "optimizer": optimizer}
    else:
        if (beta is not None or decay is not None) and optimizer != "icem":
            raise ValueError("--beta and --decay are iCEM settings: give them with --optimizer icem")
        budget = {"num_candidates": candidates, "horizon": horizon, "iterations": iterations,
                  "num_elites": elites, "optimizer": optimizer, "beta": beta, "decay": decay}
    return {k: v for k, v in budget.items() if v is not None}


#: what one (unit, episode) task and its result keep in memory until the run ends (a low estimate)
BYTES_PER_EPISODE = 512


def _check_reward_memory(sim: PersonalizedSimulator, planner: str, units: Sequence[int], episodes: int,
                         lockstep: int, budget: dict[str, Any], seed: int) -> None:
    """Refuse ``episodes`` or the planner's candidates before anything is allocated when the
    machine could not hold them: the task list, and per planned step the population's action
    sequences and predicted states over the horizon (float32, every member, about four copies;
    ``true-mpc``: float64 and one real env per candidate), ``lockstep`` episodes at once."""
    check_memory("episodes", f"{episodes} ({len(units)} units)", len(units) * episodes * BYTES_PER_EPISODE)
    if planner == "sb3":
        return
    plan = make_planner(sim.num_actions is not None, seed, **budget)
    population = getattr(plan, "num_candidates", None) or plan.num_sequences
    a = 1 if sim.num_actions is not None else int(np.prod(gym.make(sim.env_id).action_space.shape))
    d = sim.state_dim
    if planner == "true-mpc":
        one_env = env_bytes(persim_gym.family(sim.env_id).entry_point, d)
        need = population * (plan.horizon * (a + 4 * d) * 8 + one_env)
    else:
        need = lockstep * population * plan.horizon * (a + 4 * sim.members * d) * 4
    check_memory("candidates", f"{population} (horizon {plan.horizon})", need)


def planner_settings(sim: PersonalizedSimulator, planner: str, seed: int = 0, bf16: bool = False,
                     uncertainty_penalty: float = 0.0, **budget: Any) -> dict[str, Any]:
    """Every setting of the planner a run used (for result files): its class, all its fields
    (candidates, horizon, elites, rounds, smoothing, ...), bf16, the uncertainty penalty and the
    seed."""
    import dataclasses

    plan = make_planner(sim.num_actions is not None, seed, **budget)
    return {"planner": planner, "sequences_per_step": plan.sequences_per_step,
            "optimizer": type(plan).__name__, **dataclasses.asdict(plan),
            "bf16": bool(bf16 and planner == "mpc"),
            "uncertainty_penalty": float(uncertainty_penalty) if planner == "mpc" else 0.0, "seed": seed}


def make_actor(planner: str, sim: PersonalizedSimulator, unit: int, policy_file: str | None = None,
               seed: int = 0, bf16: bool = False, trust_policy_file: bool = False,
               uncertainty_penalty: float = 0.0, **budget: Any
               ) -> tuple[Callable[[np.ndarray, np.ndarray], Any], Callable[[], None]]:
    """``(act(obs, state), reset())`` for one unit with the chosen decision maker; ``budget``
    overrides planner settings (see :func:`make_planner`); ``uncertainty_penalty`` is the
    learned-simulator planner's pessimism (:class:`~persim_agent.planning.SimulatorEvaluator`)."""
    if planner not in PLANNERS:
        raise ValueError(f"planner must be one of {', '.join(PLANNERS)}, got {planner!r}")
    if uncertainty_penalty and planner != "mpc":
        raise ValueError(f"uncertainty_penalty applies to planning in the learned simulator "
                         f"(planner 'mpc'), not {planner!r}; got {uncertainty_penalty}")
    discrete = sim.num_actions is not None
    plan = make_planner(discrete, seed, **budget)
    if planner == "sb3":
        if not policy_file:
            raise ValueError("planner 'sb3' needs --policy FILE (from `persim policy train`)")
        if not Path(policy_file).exists():
            raise FileNotFoundError(f"policy file {policy_file!r} does not exist")
        card = _card_of(policy_file)
        if card.get("recipe"):   # written by persim policy train: its observations and settings
            from persim_agent.policy_training import policy_actor

            act = policy_actor(policy_file, card, sim, unit)
            return (lambda obs, state: act(obs)), (lambda seed=None: None)
        model = _load_sb3(policy_file, sim.env_id, trust_policy_file)
        return (lambda obs, state: model.predict(obs, deterministic=True)[0]), (lambda seed=None: None)
    if planner == "true-mpc":
        k = plan.max_sequences if isinstance(plan, ICEM) else (
            plan.num_sequences if discrete else plan.num_candidates)
        agent = MPCAgent(TrueEnvEvaluator(sim.env_id, sim.units[unit], k, default_shaping(sim.env_id)),
                         planner=plan)
    else:
        agent = MPCAgent(sim, unit, plan, shaping=default_shaping(sim.env_id), bf16=bf16,
                         uncertainty_penalty=uncertainty_penalty)
    return agent.act, agent.reset


def _card_of(path: str | Path) -> dict[str, Any]:
    """The JSON card beside a policy file ({} where there is none or it is not a JSON object)."""
    card = Path(path).with_suffix(".json")
    try:
        c = json.loads(card.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return c if isinstance(c, dict) else {}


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
        try:
            c = json.loads(card.read_text())
            algo = c["algo"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise ValueError(f"{card} is not a policy card naming an algorithm ('algo')") from None
        return load_weights(path, env_id, algo, c.get("policy_kwargs"))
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


def evaluate_reward(sim: PersonalizedSimulator, planner: str, units: Sequence[int] | None = None,
                    episodes: int = 20, seed: int = 0, policy_file: str | None = None,
                    progress: bool = True, bf16: bool = False, trust_policy_file: bool = False,
                    backend: str | None = None, address: str | None = None,
                    uncertainty_penalty: float = 0.0, lockstep: int = 1, **budget: Any) -> list[UnitReward]:
    """Return of ``episodes`` real episodes per unit (default: units 0-4, the test agents);
    ``trust_policy_file`` lets SB3 load a bare policy zip (see :func:`_load_sb3`). Every
    episode is one task seeded by (seed, unit, episode) alone, so ``backend="ray"`` (episodes
    spread over a Ray cluster, :mod:`persim_core.backend`) gives the same returns as serial.
    ``lockstep`` > 1 (planner ``"mpc"``): that many episodes, of any units, run side by side in
    one task, their decisions planned together (:func:`~persim_agent.planning.plan_together`):
    the same planners and seeds at a fraction of the compute (returns equal to serial ones up to
    the batched matmuls' rounding, see ``plan_together``); ``seconds_per_action`` is then the
    batch's time shared among its episodes' steps."""
    units = list(range(5)) if units is None else list(units)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if isinstance(lockstep, bool) or not isinstance(lockstep, int) or lockstep < 1:
        raise ValueError(f"lockstep must be a positive integer, got {lockstep!r}")
    if lockstep > 1 and (planner != "mpc" or sim.context_steps):
        raise ValueError(f"lockstep plans episodes together in a PerSim or pooled simulator (planner "
                         f"'mpc'), not with planner {planner!r} and a {sim.kind} model; use lockstep 1")
    sim.check_units(units)
    _check_reward_memory(sim, planner, units, episodes, lockstep, budget, seed)
    backend, address = resolve_backend(backend, address)
    shared = {"sim": sim if backend == "serial" else sim.to_bytes(), "token": uuid.uuid4().hex,
              "planner": planner, "policy_file": policy_file, "seed": seed, "bf16": bf16,
              "trust": trust_policy_file, "penalty": uncertainty_penalty, "budget": budget,
              "progress": progress and backend == "serial"}
    _actor(shared, sim, units[0])  # bad settings fail here, before any task starts
    tasks = [(u, ep) for u in units for ep in range(episodes)]
    try:
        if lockstep == 1:
            res = run_tasks(_reward_episode, tasks, shared, backend, address,
                            desc=f"{planner} episodes", progress=progress)
        else:
            chunks = [(tuple(tasks[i:i + lockstep]),) for i in range(0, len(tasks), lockstep)]
            res = [r for part in run_tasks(_reward_lockstep, chunks, shared, backend, address,
                                           desc=f"{planner} episode batches", progress=progress)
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
    return worker_cached(("actor", shared["token"], unit), lambda: make_actor(
        shared["planner"], sim, unit, shared["policy_file"], shared["seed"], shared["bf16"],
        shared["trust"], shared["penalty"], **shared["budget"]))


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
    seed = shared["seed"]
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

    sim, seed = _shared_sim(shared), shared["seed"]
    # one evaluator with MPCAgent's settings for every episode; a planner per episode
    agent = worker_cached(("lockstep", shared["token"]), lambda: MPCAgent(
        sim, chunk[0][0], make_planner(sim.num_actions is not None, seed, **shared["budget"]),
        shaping=default_shaping(sim.env_id), bf16=shared["bf16"],
        uncertainty_penalty=shared["penalty"]))
    planners, envs, obs = [], [], []
    for unit, episode in chunk:
        plan = make_planner(sim.num_actions is not None, seed, **shared["budget"])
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
    for i, agent in enumerate(paper.lookup("test_agents", env_id) or ()):
        if all(abs(params.get(k, np.nan) - v) < 1e-12 for k, v in agent.items()):
            method = paper.lookup("reward", env_id, dataset_policy or "", paper.METHODS.get(kind, ""))
            true_env = paper.lookup("true_env_mpc", env_id)
            return (method[i] if method else None), (true_env[i] if true_env else None)
    return None, None
