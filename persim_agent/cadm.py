"""CaDM, the paper's model-based baseline (Lee et al. 2020, "Context-aware Dynamics Model for
Generalization in Model-Based Reinforcement Learning"), trained on the same offline datasets.

Where PerSim learns one factor per agent, CaDM infers the agent from its recent past: a context
encoder (an MLP 256-128-64 -> 10) reads the last ``history`` = 10 transitions (normalised state
changes and actions, zero-filled before an episode's start) and its context joins the state and
action at the input of a forward model (4 x 200 swish) that predicts the normalised state change.
A backward model of the same shape predicts s_t from (s_{t+1}, a_t, context) with loss weight
``back_coeff`` = 0.5, and each context also predicts the ``future`` = 10 transitions that follow
it, both losses reaching the encoder. ``cadm`` (Vanilla CaDM) is one deterministic model;
``cadm-pets`` (PE-TS CaDM) five probabilistic members (Gaussian heads with bounded log-variance),
each sampling its own trajectory when planning. Numbers from the authors' code
(younggyoseo/CaDM, ``mlp_cadm_ensemble_cem_dynamics.py``); every layer uses swish.

The simulator has :class:`PersonalizedSimulator`'s face (checkpoints, ``rollout``, ``frozen``
for the planners), so ``persim eval predict`` and ``persim eval reward --planner mpc`` take it
as they are: predictions take the agent's warm-up transitions as ``history`` and MPC feeds the
last ``history`` real transitions before every decision. Its unit table only names the agents;
the model never sees a unit id.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from persim_agent.hardware import training_bf16, warn_slow_bf16
from persim_agent.model import EnsembleMLP
from persim_agent.presets import checked_replace
from persim_agent.simulator import PersonalizedSimulator
from persim_agent.training import Normaliser, TrainingDiverged, TrainingHistory
from persim_core.files import check_memory
from persim_gym import family
from persim_gym.datasets import Transitions

KINDS = ("cadm", "cadm-pets")


@dataclass(frozen=True)
class CaDMPreset:
    """Architecture and schedule of CaDM (the authors' values; ``ensemble``/``probabilistic``
    set by the kind). The schedule is ``steps`` gradient steps of ``batch_size`` context windows
    (each predicting ``future`` transitions: 2,560 transitions a step, so 5,000 steps see about
    as many as PerSim's 25,000 steps of 512), at least ``epochs`` passes over the transitions."""

    history: int = 10
    future: int = 10
    context_dim: int = 10
    encoder_hidden: tuple[int, ...] = (256, 128, 64)
    hidden: tuple[int, ...] = (200, 200, 200, 200)
    back_coeff: float = 0.5
    weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    ensemble: int = 1
    probabilistic: bool = False
    batch_size: int = 256
    lr: float = 1e-3
    steps: int = 5_000
    epochs: int = 1
    val_fraction: float = 0.0     # the whole dataset trains, as the final PerSim models do
    bf16: bool = True             # bf16 autocast where fast (hardware.training_bf16; bench_cadm_precision)
    known_constraints: bool = True
    wrap_angles: bool = False     # the authors' CaDM sees raw states

    def record(self) -> dict[str, Any]:
        """The fields as a model's files record them."""
        return asdict(self)

    def override(self, **changes: Any) -> "CaDMPreset":
        """A copy with the given fields changed (``None`` values are ignored), checked."""
        positive = ("history", "future", "context_dim", "ensemble", "batch_size", "steps", "epochs")
        new = checked_replace(self, changes, "CaDM setting", positive)
        if len(new.weight_decays) != len(new.hidden) + 1:
            raise ValueError(f"weight_decays needs one value per forward layer "
                             f"({len(new.hidden) + 1}), got {len(new.weight_decays)}")
        if new.val_fraction != 0.0:
            raise ValueError("CaDM trains on every transition (val_fraction=0)")
        return new

    def planned_epochs(self, batches_per_epoch: int) -> int:
        return max(self.epochs, math.ceil(self.steps / batches_per_epoch))


def preset(kind: str, **overrides: Any) -> CaDMPreset:
    """The preset of ``kind`` (``cadm`` or ``cadm-pets``) with ``overrides`` applied."""
    if kind not in KINDS:
        raise ValueError(f"CaDM kind must be one of {', '.join(KINDS)}, got {kind!r}")
    base = CaDMPreset() if kind == "cadm" else CaDMPreset(ensemble=5, probabilistic=True)
    return base.override(**overrides)


def parameters_per_member(state_dim: int, action_in: int, p: CaDMPreset) -> int:
    """Weights and biases of one member of :class:`CaDMNetwork` (encoder, forward and backward
    models, PETS' log-variance bounds); ``action_in``: the number of actions or the action size."""
    def mlp(sizes: Sequence[int]) -> int:
        return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))
    width = state_dim + action_in + p.context_dim
    out = state_dim * (2 if p.probabilistic else 1)
    return (mlp([p.history * (state_dim + action_in), *p.encoder_hidden, p.context_dim])
            + 2 * mlp([width, *p.hidden, out]) + (2 * state_dim if p.probabilistic else 0))


def check_members_memory(state_dim: int, action_in: int, p: CaDMPreset) -> None:
    """Refuse ``p.ensemble`` members whose weights, gradients and Adam moments would not fit in
    memory, before anything is allocated."""
    check_memory("ensemble", f"{p.ensemble} (CaDM members)",
                 16 * p.ensemble * parameters_per_member(state_dim, action_in, p))


class CaDMNetwork(nn.Module):
    """Encoder, forward and backward models of ``preset.ensemble`` members, each layer one
    batched matmul over the members. Inputs are normalised; shapes lead with (M, B)."""

    def __init__(self, state_dim: int, num_actions: int | None, action_dim: int | None,
                 p: CaDMPreset, seed: int = 0):
        super().__init__()
        check_members_memory(state_dim, num_actions or action_dim, p)
        g = torch.Generator().manual_seed(seed)
        self.state_dim, self.num_actions, self.preset = state_dim, num_actions, p
        self.action_in = num_actions or action_dim
        self.members = p.ensemble
        width = state_dim + self.action_in + p.context_dim
        out = state_dim * (2 if p.probabilistic else 1)
        self.encoder = EnsembleMLP(p.ensemble, [p.history * (state_dim + self.action_in),
                                                *p.encoder_hidden, p.context_dim], g, "swish")
        self.forward_model = EnsembleMLP(p.ensemble, [width, *p.hidden, out], g, "swish")
        self.backward_model = EnsembleMLP(p.ensemble, [width, *p.hidden, out], g, "swish")
        if p.probabilistic:   # PETS' soft bounds on the log-variance, learned
            self.max_logvar = nn.Parameter(torch.full((p.ensemble, 1, state_dim), 0.5))
            self.min_logvar = nn.Parameter(torch.full((p.ensemble, 1, state_dim), -10.0))

    def action_input(self, action: torch.Tensor) -> torch.Tensor:
        """One-hot for discrete actions (ids of any shape), float for box actions."""
        if self.num_actions:
            return nn.functional.one_hot(action.long(), self.num_actions).float()
        return action.float()

    def context(self, deltas: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Contexts (M, B, C) from the past transitions' normalised state changes (M, B, K, D)
        and action inputs (M, B, K, A), zeros where there was no transition."""
        return self.encoder(torch.cat([deltas, actions], -1).flatten(-2))

    def head(self, net: EnsembleMLP, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mean (and, probabilistic, the bounded log-variance) of ``net`` at inputs ``x``."""
        return self.split(net(x))

    def split(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """A network's output as (mean, log-variance softly bounded as in PETS; ``None`` for the
        deterministic model)."""
        if not self.preset.probabilistic:
            return out, None
        mean, logvar = out.float().chunk(2, -1)
        logvar = self.max_logvar - nn.functional.softplus(self.max_logvar - logvar)
        return mean, self.min_logvar + nn.functional.softplus(logvar - self.min_logvar)

    def weight_penalty(self) -> torch.Tensor:
        """The authors' per-layer L2 decays on the forward and backward models."""
        total = torch.zeros(())
        for net in (self.forward_model, self.backward_model):
            for decay, layer in zip(self.preset.weight_decays, net.layers):
                total = total + decay * layer.weight.pow(2).sum() / 2
        return total


def _windows(data: Transitions) -> tuple[np.ndarray, np.ndarray]:
    """Each transition's episode start and end (exclusive) index."""
    n = len(data)
    first = np.zeros(n, dtype=bool)
    first[np.asarray(data.episode_start)] = True
    first[0] = True
    episode = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], n]
    return starts[episode], ends[episode]


def _sample(mean: torch.Tensor, logvar: torch.Tensor, noise: torch.Generator) -> torch.Tensor:
    """A draw from the Gaussian heads' N(mean, exp(logvar))."""
    return mean + torch.randn(mean.shape, generator=noise, device=mean.device) * torch.exp(logvar / 2)


def _loss(err2: torch.Tensor, logvar: torch.Tensor | None) -> torch.Tensor:
    """Per-row loss (M, N): MSE, or the Gaussian negative log-likelihood."""
    if logvar is None:
        return err2.mean(-1)
    return (err2 * torch.exp(-logvar) + logvar).mean(-1)


def train_cadm(data: Transitions, p: CaDMPreset, num_actions: int | None, seed: int = 0,
               device: str = "cpu", progress: bool = True
               ) -> tuple[CaDMNetwork, Normaliser, TrainingHistory]:
    """Fit CaDM on ``data``: Adam on the forward loss plus ``back_coeff`` x the backward loss
    over each sampled context's ``future`` transitions, each member its own shuffling."""
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    dev = torch.device(device)
    hit = family(data.env_id).constraint_hit
    keep = np.ones(len(data), dtype=bool)
    if p.known_constraints and hit is not None:   # transitions a known rule shaped: not targets
        keep = ~np.asarray(hit(data.obs, data.next_obs), dtype=bool)
    norm = Normaliser.fit(data.obs[keep], data.next_obs[keep])
    mean, std, dstd = norm.tensors(dev)
    obs = torch.as_tensor(data.obs, dtype=torch.float32, device=dev)
    nxt = torch.as_tensor(data.next_obs, dtype=torch.float32, device=dev)
    x_all, xn_all, y_all = (obs - mean) / std, (nxt - mean) / std, (nxt - obs) / dstd
    net = CaDMNetwork(data.obs.shape[1], num_actions, None if num_actions else data.action.shape[1],
                      p, seed).to(dev)
    a_all = net.action_input(torch.as_tensor(data.action, device=dev))
    start, end = (torch.as_tensor(v, device=dev) for v in _windows(data))
    usable = torch.as_tensor(keep, device=dev)
    m, bs, k, f = p.ensemble, p.batch_size, p.history, p.future
    n_batches = max(1, math.ceil(len(data) / bs))
    epochs = p.planned_epochs(n_batches)
    opt = torch.optim.Adam(net.parameters(), lr=p.lr)
    gen = torch.Generator(device="cpu").manual_seed(seed + 1)
    hist = TrainingHistory(planned_epochs=epochs, batches_per_epoch=n_batches,
                           excluded=int((~keep).sum()), bf16=training_bf16(p.bf16, dev))
    past, ahead = torch.arange(-k, 0, device=dev), torch.arange(f, device=dev)
    bar = tqdm(range(epochs), desc=f"train cadm{'-pets' if p.probabilistic else ''}", unit="epoch",
               disable=not progress)
    for epoch in bar:
        net.train()
        order = torch.stack([torch.randperm(len(data), generator=gen) for _ in range(m)]).to(dev)
        total = 0.0
        for b in range(n_batches):
            base = order[:, b * bs:(b + 1) * bs]                              # (M, B)
            h_idx = base[..., None] + past                                     # (M, B, K)
            h_ok = (h_idx >= start[base][..., None]).unsqueeze(-1)
            h_idx = h_idx.clamp(min=0)
            f_idx = base[..., None] + ahead                                    # (M, B, F)
            f_ok = f_idx < end[base][..., None]
            f_idx = torch.minimum(f_idx, end[base][..., None] - 1)
            f_ok = f_ok & usable[f_idx]
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=hist.bf16):
                ctx = net.context(y_all[h_idx] * h_ok, a_all[h_idx] * h_ok)     # (M, B, C)
                ctx = ctx.unsqueeze(2).expand(*f_idx.shape, -1).reshape(m, -1, p.context_dim)
                rows = f_idx.reshape(m, -1)
                a = a_all[rows]
                fwd, fwd_lv = net.head(net.forward_model, torch.cat([x_all[rows], a, ctx], -1))
                bwd, bwd_lv = net.head(net.backward_model, torch.cat([xn_all[rows], a, ctx], -1))
            ok = f_ok.reshape(m, -1).float()
            per_row = (_loss((fwd.float() - y_all[rows]).pow(2), fwd_lv)
                       + p.back_coeff * _loss((bwd.float() + y_all[rows]).pow(2), bwd_lv))
            loss = (per_row * ok).sum() / ok.sum().clamp(min=1)
            objective = m * loss + net.weight_penalty().to(dev)   # each member its own mean loss
            if p.probabilistic:
                objective = objective + 0.01 * (net.max_logvar.sum() - net.min_logvar.sum())
            if not torch.isfinite(objective):
                raise TrainingDiverged(f"CaDM training loss became {objective.item()} at epoch "
                                       f"{epoch}, batch {b}; lower the learning rate (lr={p.lr:g})")
            opt.zero_grad(set_to_none=True)
            objective.backward()
            opt.step()
            total += loss.item()
        hist.train_loss.append(total / n_batches)
        hist.steps = (epoch + 1) * n_batches
        hist.best_epoch = epoch
        bar.set_postfix(train=f"{hist.train_loss[-1]:.4g}")
    net.eval()
    hist.seconds = time.perf_counter() - t0
    return net, norm, hist


class CaDMSimulator(PersonalizedSimulator):
    """A trained CaDM with :class:`PersonalizedSimulator`'s interface. ``rollout`` and
    ``predict`` take the agent's recent real transitions as ``history``; without it the context
    is the one of an episode's first step (no past)."""

    KINDS = KINDS

    def __init__(self, env_id: str, model: CaDMNetwork, normaliser: Normaliser,
                 units: list[dict[str, float]], preset: CaDMPreset, kind: str = "cadm",
                 dataset_id: str | None = None, history: TrainingHistory | None = None,
                 device: str = "cpu"):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
        super().__init__(env_id, model, normaliser, units, preset, kind, dataset_id, history, device)

    @property
    def context_steps(self) -> int:
        return self.preset.history

    # ------------------------------------------------------------------ context
    def context(self, history: Sequence[Any] | None, batch: int) -> torch.Tensor:
        """Contexts (M, batch, C) from ``history`` = raw ``(obs (B, T, D), actions (B, T, ...),
        next_obs (B, T, D))`` of the last T transitions (the last ``history`` used, zeros before
        them; NaN rows, as after a terminal state, count as absent), or of no past."""
        k, d, net = self.preset.history, self.state_dim, self.model
        deltas = torch.zeros(batch, k, d, device=self.device)
        acts = torch.zeros(batch, k, net.action_in, device=self.device)
        if history is not None and np.shape(history[0])[1] > 0:
            o, a, o2 = (np.asarray(x) for x in history)
            o, a, o2 = o[:, -k:], a[:, -k:], o2[:, -k:]
            if o.shape[0] != batch or o.shape != o2.shape or o.shape[-1] != d:
                raise ValueError(f"history must be (obs, actions, next_obs) of shapes ({batch}, T, {d}) "
                                 f"and ({batch}, T, ...), got {o.shape}, {a.shape}, {o2.shape}")
            t = o.shape[1]
            ok = torch.as_tensor(~(np.isnan(o).any(-1) | np.isnan(o2).any(-1)), device=self.device)
            s = torch.as_tensor(np.nan_to_num(o), dtype=torch.float32, device=self.device)
            s2 = torch.as_tensor(np.nan_to_num(o2), dtype=torch.float32, device=self.device)
            a_t = torch.as_tensor(np.nan_to_num(a) if a.dtype.kind == "f" else a, device=self.device)
            deltas[:, k - t:] = self.normalised_deltas(s, s2) * ok[..., None]
            acts[:, k - t:] = net.action_input(a_t) * ok[..., None]
        m = self.members
        with torch.no_grad():
            return net.context(deltas.expand(m, *deltas.shape), acts.expand(m, *acts.shape))

    def _next(self, ctx: torch.Tensor, state: torch.Tensor, action_in: torch.Tensor) -> torch.Tensor:
        """Raw next states (M, B, D): the forward model's mean."""
        x = torch.cat([self.normalised_states(state), action_in, ctx], -1)
        return self.next_states(state, self.model.head(self.model.forward_model, x)[0].float())

    # ------------------------------------------------------------------ prediction
    def step_tensor(self, unit: torch.Tensor, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """One step with the context of no past (see :meth:`rollout` for a given history)."""
        ctx = self.context(None, state.shape[1])
        return self._next(ctx, state, self.model.action_input(action))

    @torch.no_grad()
    def predict(self, units: Any, obs: Any, actions: Any, history: Sequence[Any] | None = None
                ) -> np.ndarray:
        """One step for each member: next states (M, B, D), the context from ``history``."""
        s = self.states_tensor(obs)
        b = s.shape[0]
        self.units_tensor(units, b)
        a = self.actions_tensor(actions, (b,))
        m = self.members
        return self._next(self.context(history, b), s.expand(m, b, -1),
                          self.model.action_input(a).expand(m, b, -1)).cpu().numpy()

    @torch.no_grad()
    def rollout(self, units: Any, obs0: Any, actions: Any, history: Sequence[Any] | None = None
                ) -> np.ndarray:
        """Open-loop rollouts (M, B, H + 1, D), each member from its own predictions, the
        context of each row fixed from its ``history`` (the warm-up transitions)."""
        s = self.states_tensor(obs0)
        b = s.shape[0]
        a_np = np.asarray(actions)
        if a_np.ndim < 2 or a_np.shape[0] != b:
            raise ValueError(f"actions must have shape ({b}, horizon, ...), got {a_np.shape}")
        h = a_np.shape[1]
        self.units_tensor(units, b)
        a = self.model.action_input(self.actions_tensor(a_np, (b, h)))
        m = self.members
        ctx = self.context(history, b)
        state = s.expand(m, b, self.state_dim)
        out = [state]
        for t in range(h):
            state = self._next(ctx, state, a[:, t].expand(m, b, -1))
            out.append(state)
        return torch.stack(out, dim=2).cpu().numpy()

    def frozen(self, bf16: bool = False) -> "FrozenCaDM":
        if bf16:
            warn_slow_bf16(self.device)
        return FrozenCaDM(self, torch.bfloat16 if bf16 else torch.float32)

    def training_summary(self) -> dict[str, Any]:
        h, p = self.history, self.preset
        return {"epochs_trained": h.epochs, "epochs_planned": h.planned_epochs,
                "gradient_steps": h.steps, "batches_per_epoch": h.batches_per_epoch,
                "best_epoch": h.best_epoch, "stopped_early": False, "val_mse": float("nan"),
                "train_seconds": None if h.seconds is None else round(h.seconds, 1),
                "batch_size": p.batch_size, "rank": None,
                "min_steps": p.steps, "min_epochs": p.epochs, "val_fraction": 0.0, "lr": p.lr,
                "bf16": h.used_bf16(p.bf16), "known_constraints": p.known_constraints,
                "excluded_by_known_constraint": h.excluded, "members": self.members,
                "history": p.history, "future": p.future, "probabilistic": p.probabilistic}

    @classmethod
    def from_payload(cls, payload: dict[str, Any], device: str = "cpu") -> "CaDMSimulator":
        """The simulator of a checked checkpoint payload (see :meth:`PersonalizedSimulator.load`)."""
        raw = payload["preset"]
        p = CaDMPreset(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()
                          if k in CaDMPreset.__dataclass_fields__})
        net = CaDMNetwork(payload["state_dim"], payload["num_actions"],
                          None if payload["num_actions"] else payload["action_shape"][0], p)
        net.load_state_dict(payload["state_dict"])
        net.eval()
        norm = Normaliser(**{k: np.asarray(v) for k, v in payload["normaliser"].items()})
        hist = TrainingHistory(**{k: v for k, v in payload["history"].items()
                                  if k in TrainingHistory.__dataclass_fields__})
        return cls(payload["env_id"], net, norm, payload["units"], p, payload["kind"],
                   payload["dataset_id"], hist, device)


class FrozenCaDM:
    """CaDM's forward model for planners (``FrozenDynamics``' face): ``factors`` joins the
    actions' inputs and the current context, ``step`` predicts. :meth:`observe` sets the context
    from the last real transitions; PE-TS members sample their own trajectories from a seeded
    generator."""

    def __init__(self, sim: CaDMSimulator, dtype: torch.dtype):
        self.sim = sim
        self._forward = sim.model.forward_model.frozen(dtype)
        self._ctx = sim.context(None, 1)
        self._noise = torch.Generator(device=sim.device).manual_seed(0) \
            if sim.preset.probabilistic else None

    def observe(self, history: Sequence[Any] | None) -> None:
        """The context of the agent's last transitions ``(obs (T, D), actions (T, ...),
        next_obs (T, D))``, T ≤ ``history`` (``None``: the start of an episode)."""
        self._ctx = self.sim.context(None if history is None else [np.asarray(x)[None] for x in history], 1)

    @torch.no_grad()
    def factors(self, unit: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        a = self.sim.model.action_input(action)
        return torch.cat([a, self._ctx.expand(*a.shape[:2], -1)], -1)

    @torch.no_grad()
    def step(self, state: torch.Tensor, uw: torch.Tensor) -> torch.Tensor:
        sim = self.sim
        out = self._forward(torch.cat([sim.normalised_states(state), uw], -1)).float()
        mean, logvar = sim.model.split(out)
        return sim.next_states(state, mean if logvar is None else _sample(mean, logvar, self._noise))

    def step_members(self, *args: Any) -> torch.Tensor:
        raise ValueError("PersonalizedSim-v0 needs a PerSim or pooled simulator; CaDM's context "
                         "comes from real transitions, which a learned env does not have")


def fit(data: Transitions, kind: str = "cadm", seed: int = 0, device: str = "cpu",
        progress: bool = True, dataset_id: str | None = None, **overrides: Any) -> CaDMSimulator:
    """Train CaDM (``kind`` ``cadm`` or ``cadm-pets``) on loaded transitions."""
    import gymnasium as gym

    p = preset(kind, **overrides)
    space = gym.make(data.env_id).action_space
    num_actions = int(space.n) if isinstance(space, gym.spaces.Discrete) else None
    net, norm, hist = train_cadm(data, p, num_actions, seed, device, progress)
    return CaDMSimulator(data.env_id, net, norm, data.units, p, kind, dataset_id, hist, device)
