"""Synthetic experience of one agent from its learned simulator (appendix F.4), for offline
learners that have too little data of that agent.

Each episode starts from the real env's initial-state distribution; MPC plans a whole action
sequence inside the simulator (the paper's random shooting or CEM), the simulator executes all of
it (or its first ``execute`` steps), and planning starts afresh where it stopped, until the episode
terminates or reaches the env's time limit. Rewards and terminations are the env family's own
functions; MountainCar's planner ranks plans with the position bonus
(:func:`~persim_agent.decisions.default_shaping`) but the recorded reward is the true -1 per step.
"""

from __future__ import annotations


import numpy as np
from tqdm.auto import tqdm

from persim_agent.decisions import default_shaping
from persim_agent.planning import PlannerSettings, SimulatorEvaluator, planner_settings
from persim_agent.sim_env import PersonalizedSimEnv
from persim_agent.simulator import PersonalizedSimulator
from persim_gym.datasets import Transitions


def synthetic_episodes(sim: PersonalizedSimulator, unit: int, episodes: int = 5, seed: int = 0,
                       member: str = "mean", execute: int | None = None, progress: bool = True,
                       plan: PlannerSettings | None = None) -> Transitions:
    """``episodes`` MPC-planned episodes of ``unit`` inside ``sim`` as flat transitions (the
    layout of :func:`persim_gym.datasets.load_transitions`; ``unit`` column = ``unit``).
    ``member``: step with the ensemble mean or one random member per episode (see
    ``PersonalizedSim-v0``); ``execute``: steps of each plan carried out before replanning
    (default: the whole plan, as published; 1 is ordinary MPC); ``plan``: the planner's
    settings (default: the paper's for the action space)."""
    for name, v in (("episodes", episodes), ("execute", 1 if execute is None else execute)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    env = PersonalizedSimEnv(sim, unit=unit, member=member)
    discrete = sim.num_actions is not None
    planner = (plan or planner_settings(discrete)).build(seed)
    # plans are scored in the world that executes them: the ensemble mean, or all members
    evaluator = SimulatorEvaluator(sim, unit, propagation="mean" if member == "mean" else "members",
                                   shaping=default_shaping(sim.env_id))
    space = env.action_space
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "next_obs", "reward", "terminated",
                                             "truncated")}
    starts = []
    for ep in tqdm(range(episodes), desc=f"synthetic unit {unit}", unit="ep", disable=not progress):
        obs, _ = env.reset(seed=seed + ep)
        starts.append(len(rows["reward"]))
        done = False
        while not done:
            planner.reset()
            evaluator.set_start(obs)
            planner(evaluator)
            plan = (planner.plan if discrete
                    else np.clip(planner.mean, space.low, space.high).astype(space.dtype))
            for a in plan[:execute]:
                nxt, r, term, trunc, _ = env.step(a)
                for key, v in zip(rows, (obs, a, nxt, r, term, trunc)):
                    rows[key].append(v)
                obs, done = nxt, term or trunc
                if done:
                    break
    n = len(rows["reward"])
    return Transitions(
        env_id=sim.env_id,
        obs=np.asarray(rows["obs"], dtype=np.float32),
        action=np.asarray(rows["action"]),
        next_obs=np.asarray(rows["next_obs"], dtype=np.float32),
        reward=np.asarray(rows["reward"], dtype=np.float64),
        terminated=np.asarray(rows["terminated"], dtype=bool),
        truncated=np.asarray(rows["truncated"], dtype=bool),
        unit=np.full(n, int(unit)),
        units=list(sim.units),
        episode_start=np.asarray(starts),
    )
