"""The family record of each heterogeneous environment: its parameters, its known reward and
termination functions, and its published agents (the appendix's Table 4)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from persim_gym.params import Param, validate, validate_batch

#: ``f(obs, action, next_obs) -> array`` over any leading batch shape, numpy or torch.
TransitionFn = Callable[[Any, Any, Any], Any]


@dataclass(frozen=True)
class PolicyTraining:
    """How the behaviour (logging) and test policies of one family are trained with SB3: training
    stops at the first evaluation (10 episodes) whose mean return reaches the target, or after
    ``max_steps``; ``kwargs`` go to the SB3 algorithm."""

    algo: str
    max_steps: int
    pure_target: float
    test_target: float
    eval_every: int
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Family:
    """Everything known about one environment family without simulating it.

    ``reward`` and ``terminated`` are pure batched functions of ``(obs, action, next_obs)`` that
    accept numpy arrays or torch tensors; the environment's own ``step`` calls them, and so do the
    planners and the learned simulator.
    """

    env_id: str
    params: tuple[Param, ...]
    reward: TransitionFn
    terminated: TransitionFn
    test_agents: tuple[Mapping[str, float], ...]
    policy_training_agents: tuple[Mapping[str, float], ...]
    max_episode_steps: int
    #: probability with which the published code's test policy acted uniformly at random while
    #: scoring prediction (its DQN test agents were called without ``eval=True``: 0.9)
    paper_test_epsilon: float = 0.0
    #: a short name per observation dimension (for tables and pictures)
    state_names: tuple[str, ...] = ()
    #: a rule every agent's next state obeys, ``next_obs -> next_obs`` (numpy or torch): the
    #: learned simulator applies it to each prediction (MountainCar: the left wall stops the car)
    known_constraint: Callable[[Any], Any] | None = None
    #: ``(obs, next_obs) -> mask`` of the transitions that rule shaped; training leaves them out,
    #: since they tell nothing about an agent's physics that the rule does not
    constraint_hit: Callable[[Any, Any], Any] | None = None
    #: the name in dataset ids and file names (``persim/<short_name>/random-v0``)
    short_name: str = ""
    #: ``"module:attr"`` under ``persim_gym.envs`` of the single env and of the vector env
    entry_point: str = ""
    vector_entry_point: str = ""
    #: how its behaviour and test policies are trained (``persim behaviour train``)
    policy_training: PolicyTraining | None = None
    #: ``persim_agent.ModelPreset`` fields of its simulator (the rest: the appendix's defaults)
    model: Mapping[str, Any] = field(default_factory=dict)
    #: ``persim_agent.reproduce.Budget`` fields of ``persim reproduce --quick``
    quick_budget: Mapping[str, Any] = field(default_factory=dict)
    #: ``states (..., H, D) -> score`` added when ranking plans (never reported): the published
    #: planners' shaping where the true reward gives a planner nothing to rank
    planning_bonus: Callable[[Any], Any] | None = None
    #: ``states (..., D) -> potential``: potential-based shaping for policies trained in a learned
    #: simulator (``SimVecEnv(shaping=w)`` adds ``w * (gamma * phi(s') - phi(s))`` to the training
    #: reward, which leaves the optimal policy unchanged, Ng et al. 1999); never reported
    potential: Callable[[Any], Any] | None = None
    #: where it comes in listings and tables (the paper's order: MountainCar, CartPole, HalfCheetah)
    order: int = 100
    #: state indices that are free angles in radians (HalfCheetah's root angle, which winds up
    #: by 2 pi with every somersault): the dynamics repeat every 2 pi, so the learned simulator's
    #: networks see them wrapped into [-pi, pi) (:meth:`wrap_angles`)
    angles: tuple[int, ...] = ()

    def wrap_angles(self, states: Any) -> Any:
        """A copy of ``states`` (..., D), numpy or torch, with the :attr:`angles` wrapped into
        [-pi, pi); ``states`` itself when the family has none."""
        if not self.angles:
            return states
        out = states.clone() if hasattr(states, "clone") else np.array(states, copy=True)
        for i in self.angles:
            out[..., i] = (out[..., i] + np.pi) % (2 * np.pi) - np.pi
        return out

    @property
    def covariates(self) -> tuple[str, ...]:
        """Names of the parameters in which agents differ."""
        return tuple(p.name for p in self.params if p.varied)

    @property
    def defaults(self) -> dict[str, float]:
        return {p.name: p.default for p in self.params}

    def validate(self, values: Mapping[str, object]) -> dict[str, float]:
        """All parameters of one agent, checked, defaults filled in."""
        return validate(self.params, values, self.env_id)

    def episode_limit(self, max_episode_steps: object = None) -> int:
        """The step limit a vector env truncates at: ``max_episode_steps`` (a positive integer) or,
        given None, the family's."""
        if max_episode_steps is None:
            return self.max_episode_steps
        if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)) \
                or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer or None (the family's "
                             f"{self.max_episode_steps}), got {max_episode_steps!r}")
        return int(max_episode_steps)

    def validate_batch(self, values: Mapping[str, object], num_envs: int) -> dict[str, np.ndarray]:
        """Per-env parameter arrays of shape ``(num_envs,)``, checked, defaults filled in."""
        return validate_batch(self.params, values, num_envs, self.env_id)

    def switched(self, made_with: Mapping[str, Any], options: Mapping[str, Any] | None,
                 num_envs: int | None = None, allowed: tuple[str, ...] = ()) -> dict[str, Any] | None:
        """The agent a ``reset(options={"params": {...}})`` switches to (names left out keep the
        values the env was made with), checked; ``None`` when the options ask for no switch.
        With ``num_envs`` the values are per-env arrays, as in the vector envs. Keys other than
        ``params`` and the base env's own options (``allowed``) are refused, not ignored."""
        if options is not None and not isinstance(options, Mapping):
            raise ValueError(f"reset options must be a dict (e.g. {{'params': {{...}}}}), got {options!r}")
        unknown = sorted(map(str, set(options or ()) - {"params", *allowed}))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown} for {self.env_id}; known: "
                             f"{', '.join(['params', *allowed])}")
        if not options or options.get("params") is None:
            return None
        if not isinstance(options["params"], Mapping):
            raise ValueError(f"reset option params must be a dict of parameter values (e.g. "
                             f"{{'params': {{'force': 10.0}}}}), got {options['params']!r}"[:300])
        merged = {**made_with, **options["params"]}
        return self.validate(merged) if num_envs is None else self.validate_batch(merged, num_envs)

    def sample_agents(
        self, n: int, seed: int, include_test_agents: bool = True
    ) -> list[dict[str, float]]:
        """``n`` agents as covariate dicts: units 0-4 the test agents (when included), the rest
        drawn independently and uniformly over the training ranges."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n!r}")
        fixed = [dict(a) for a in self.test_agents] if include_test_agents else []
        if len(fixed) > n:
            raise ValueError(
                f"n={n} agents cannot hold the {len(fixed)} test agents of {self.env_id}; "
                f"use n >= {len(fixed)} or include_test_agents=False"
            )
        rng = np.random.default_rng(seed)
        varied = [p for p in self.params if p.varied]
        draws = rng.uniform(
            [p.train_low for p in varied], [p.train_high for p in varied],
            size=(n - len(fixed), len(varied)),
        )
        return fixed + [{p.name: float(x) for p, x in zip(varied, row)} for row in draws]

    def nearest(self, agent: Mapping[str, float], candidates: tuple[Mapping[str, float], ...]) -> int:
        """Index of the candidate nearest to ``agent`` in covariates normalised by their ranges."""
        varied = [p for p in self.params if p.varied]
        scale = np.array([p.train_high - p.train_low for p in varied])
        a = np.array([agent[p.name] for p in varied]) / scale
        c = np.array([[cand[p.name] for p in varied] for cand in candidates]) / scale
        return int(np.argmin(((c - a) ** 2).sum(axis=1)))


_FAMILIES: dict[str, Family] = {}


def register_family(fam: Family) -> Family:
    _FAMILIES[fam.env_id] = fam
    return fam


def family(env_id: str) -> Family:
    """The :class:`Family` record of ``env_id`` (e.g. ``"HeteroCartPole-v0"``)."""
    key = env_id.split(":", 1)[-1]
    if key not in _FAMILIES:
        raise ValueError(f"unknown environment {env_id!r}; known: {', '.join(_FAMILIES)}")
    return _FAMILIES[key]


def checked_env_id(value: object, source: str) -> str:
    """``value`` if it is exactly the id of a registered persim family, else a one-line
    ``ValueError`` naming ``source``. For ids read from files: :func:`family` accepts
    ``"module:id"``, but ``gym.make`` imports the module named before a colon, which runs code."""
    if isinstance(value, str) and value in _FAMILIES:
        return value
    raise ValueError(f"{source}: env id {value!r} is not a persim environment; one of "
                     f"{', '.join(f.env_id for f in families())}")


def families() -> tuple[Family, ...]:
    """Every registered family, in table order."""
    return tuple(sorted(_FAMILIES.values(), key=lambda f: (f.order, f.env_id)))


def never(obs: Any, action: Any, next_obs: Any) -> Any:
    """The termination of a family whose episodes never end (batched; numpy or torch)."""
    return array_namespace(next_obs).zeros_like(next_obs[..., 0]) != 0


def array_namespace(x: Any) -> Any:
    """``torch`` for a torch tensor, ``numpy`` otherwise: lets one function serve both."""
    if type(x).__module__.startswith("torch"):
        import torch

        return torch
    return np
