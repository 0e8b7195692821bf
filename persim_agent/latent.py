"""Agents that contributed no data (appendix F.5): give them an agent factor and the whole
machinery (predict, rollout, MPC, ``PersonalizedSim-v0``) serves them like a training unit.

Two ways to get the factor:

- :func:`fit_covariate_map`: an MLP (2 x 64) from covariates to agent factors, learned from the
  factors of a fraction ``p`` of the training units (the paper's experiment);
- :func:`infer_factors`: from k transitions of the new agent's own experience, fitting only its
  factor with every encoder frozen (no covariates needed).

:func:`add_agent` appends the factor as a new unit of the simulator and returns its id.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
import io
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

import persim_gym
from persim_agent.simulator import CHECKPOINT_NAME, PersonalizedSimulator
from persim_core.files import digest_matches, is_sha256, load_weights, read_regular_file, save_with_digest

LATENT_NAME = "latent.pt"
#: how far beyond the learned units' largest factor an added agent's may reach
FACTOR_LIMIT = 1000.0


def unit_factors(sim: PersonalizedSimulator) -> torch.Tensor:
    """The learned agent factors of all units, (M, N, r)."""
    if sim.kind != "persim":
        raise ValueError(f"a {sim.kind} simulator has no agent factors")
    return (sim.model.unit_table + sim.model.unit_bias).detach()


def latent_file(path: str | Path) -> Path:
    """Where a model's covariate map lives: ``latent.pt`` in the model's folder, given as the
    folder or as its ``simulator.pt`` (never that file itself); any other file name as given."""
    path = Path(path)
    if path.is_dir() and path.name != LATENT_NAME:   # a folder named latent.pt is never descended into
        return path / LATENT_NAME
    return path.with_name(LATENT_NAME) if path.name == CHECKPOINT_NAME else path


@dataclass
class CovariateMap:
    """Covariates -> agent factors of every member (normalised by the training ranges)."""

    env_id: str
    covariates: tuple[str, ...]
    net: nn.Module
    members: int
    rank: int
    fraction: float
    train_units: list[int]
    #: the SHA-256 of the simulator it was fitted to (its factors live in that model's space only)
    simulator_sha256: str

    def _x(self, params: Mapping[str, float]) -> torch.Tensor:
        fam = persim_gym.family(self.env_id)
        full = fam.validate(params)
        by = {p.name: p for p in fam.params}
        return torch.tensor([[(full[c] - by[c].train_low) / (by[c].train_high - by[c].train_low)
                              for c in self.covariates]], dtype=torch.float32)

    @torch.no_grad()
    def __call__(self, params: Mapping[str, float]) -> torch.Tensor:
        """Factors (M, r) for one agent's parameters (:func:`add_agent` refuses non-finite or
        far-off ones)."""
        return self.net(self._x(params)).view(self.members, self.rank)

    def save(self, path: str | Path) -> Path:
        """Write the map to :func:`latent_file` of ``path`` (weights only, with a digest)."""
        file = latent_file(path)
        state = {"env_id": self.env_id, "covariates": list(self.covariates), "members": self.members,
                 "rank": self.rank, "fraction": self.fraction, "train_units": self.train_units,
                 "simulator_sha256": self.simulator_sha256, "state_dict": self.net.state_dict()}
        return save_with_digest(file, state)

    @classmethod
    def load(cls, path: str | Path, sim: PersonalizedSimulator | None = None) -> "CovariateMap":
        """Read :meth:`save`'s file; a damaged one, or one fitted for another simulator than
        ``sim`` (env, members, rank), is a one-line ``ValueError``."""
        file = latent_file(path)
        if not file.exists():
            raise FileNotFoundError(f"no covariate map at {file}; fit one with `persim latent fit "
                                    f"--model {path}`")
        try:
            data = read_regular_file(file, "covariate map")
        except ValueError as e:
            raise ValueError(f"{e}; refit it with `persim latent fit --force`") from None
        try:
            d = load_weights(io.BytesIO(data))
            if not isinstance(d, dict) or not digest_matches(d):
                raise ValueError("digest")
        except Exception as e:  # torch and pickle raise several types
            why = "changed after it was written" if str(e) == "digest" else type(e).__name__
            raise ValueError(f"{file} is damaged or not a persim covariate map ({why}); "
                             f"refit it with `persim latent fit --force`") from None
        _check_fields(file, d, sim)
        try:
            net = _mlp(len(d["covariates"]), d["members"] * d["rank"])
            net.load_state_dict(d["state_dict"])
        except Exception as e:  # load_state_dict raises several types
            raise ValueError(f"{file} is damaged or not a persim covariate map ({type(e).__name__}); "
                             f"refit it with `persim latent fit --force`") from None
        if not all(bool(torch.isfinite(t).all()) for t in net.state_dict().values()):
            raise ValueError(f"{file} holds non-finite weights (a diverged fit?); refit it with "
                             f"`persim latent fit --force`")
        with torch.no_grad():   # finite weights can still overflow float32 (3e38): probe the box
            corners = torch.cartesian_prod(*[torch.tensor([0.0, 0.5, 1.0])] * len(d["covariates"]))
            probe = net(corners.view(-1, len(d["covariates"])))
        if not bool(torch.isfinite(probe).all()):
            raise ValueError(f"{file}: its factors are not finite over the training ranges (weights "
                             f"beyond float32's range); refit it with `persim latent fit --force`")
        return cls(d["env_id"], tuple(d["covariates"]), net.eval(), d["members"], d["rank"],
                   d["fraction"], d["train_units"], d["simulator_sha256"])


def _positive(v: object) -> bool:
    return type(v) is int and v > 0


#: a covariate map's fields: what each must be, and its check
_FIELDS = {
    "env_id": ("a string", lambda v: isinstance(v, str)),
    "covariates": ("a list of parameter names", lambda v: isinstance(v, list) and all(
        isinstance(c, str) for c in v)),
    "members": ("an int > 0", _positive),
    "rank": ("an int > 0", _positive),
    "fraction": ("a number in (0, 1]", lambda v: type(v) in (int, float) and 0 < v <= 1),
    "train_units": ("a list of distinct unit ids (ints >= 0)", lambda v: isinstance(v, list) and all(
        type(u) is int and u >= 0 for u in v) and len(set(v)) == len(v)),
    "simulator_sha256": ("the SHA-256 of the simulator it was fitted to (64 hex digits)",
                         is_sha256),
    "state_dict": ("a dict of tensors", lambda v: isinstance(v, dict) and all(
        map(torch.is_tensor, v.values()))),
}


def _check_fields(file: Path, d: dict, sim: PersonalizedSimulator | None) -> None:
    """A loaded covariate map's fields are what :func:`fit_covariate_map` writes, for ``sim``'s
    env, members, rank and units; else one ``ValueError`` naming the file and the field."""
    refit = "refit it with `persim latent fit --force`"
    for k, (allowed, ok) in _FIELDS.items():
        if not ok(d.get(k)):
            raise ValueError(f"{file}: field {k} = {d.get(k)!r:.40} ({type(d.get(k)).__name__}); "
                             f"it must be {allowed}; {refit}")
    try:
        fam = persim_gym.family(persim_gym.checked_env_id(d["env_id"], str(file)))
    except ValueError as e:
        raise ValueError(f"{e}; {refit}") from None
    if sim is not None:
        want = (sim.env_id, sim.members, sim.preset.rank)
        if (d["env_id"], d["members"], d["rank"]) != want:
            raise ValueError(f"{file} was fitted for another simulator ({d['env_id']}, "
                             f"{d['members']} members, rank {d['rank']}; this one: {want[0]}, "
                             f"{want[1]} members, rank {want[2]}); {refit}")
        if d["simulator_sha256"] != sim.weights_sha256:   # same shapes, another model's factors
            raise ValueError(f"{file} was fitted for another simulator (its weights' SHA-256 "
                             f"{d['simulator_sha256'][:12]}..., this one's {sim.weights_sha256[:12]}...); "
                             f"{refit}")
    if tuple(d["covariates"]) != fam.covariates:
        raise ValueError(f"{file}: field covariates = {d['covariates']!r:.60}; it must be "
                         f"{list(fam.covariates)}, the covariates of {fam.env_id} in that order; {refit}")
    units = len(sim.units) if sim is not None else None
    if len(d["train_units"]) < 2 or (units is not None and max(d["train_units"]) >= units):
        raise ValueError(f"{file}: field train_units = {d['train_units']!r:.60}; it must list at least "
                         f"2 units{f' of 0..{units - 1}' if units else ''}; {refit}")
    bias = d["state_dict"].get("4.bias")
    if bias is None or tuple(bias.shape) != (d["members"] * d["rank"],):
        raise ValueError(f"{file}: field state_dict does not hold the network of {d['members']} "
                         f"members x rank {d['rank']}; {refit}")


def _mlp(n_in: int, n_out: int) -> nn.Module:
    return nn.Sequential(nn.Linear(n_in, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, n_out))


def fit_covariate_map(sim: PersonalizedSimulator, fraction: float = 1.0, seed: int = 0,
                      epochs: int = 2000, lr: float = 1e-3, exclude: tuple[int, ...] = ()
                      ) -> CovariateMap:
    """Learn covariates -> factors from a random ``fraction`` of the simulator's units (never the
    ``exclude``d ones, e.g. the test agents when they play the unseen agents)."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    fam = persim_gym.family(sim.env_id)
    target = unit_factors(sim)                                   # (M, N, r)
    m, n, r = target.shape
    rng = np.random.default_rng(seed)
    pool = np.setdiff1d(np.arange(n), np.asarray(exclude, dtype=int))
    if len(pool) < 2:
        raise ValueError(f"a covariate map is fitted on at least 2 units; this simulator has {len(pool)} "
                         f"to fit on ({n} units{f', {n - len(pool)} excluded' if n > len(pool) else ''})")
    if round(fraction * len(pool)) < 2:   # was quietly 2 units, and the map recorded the fraction
        raise ValueError(f"fraction {fraction:g} of {len(pool)} units leaves fewer than the 2 a covariate "
                         f"map is fitted on; give at least {math.ceil(1.5e4 / len(pool)) / 1e4:g}")
    train = np.sort(rng.choice(pool, size=int(round(fraction * len(pool))), replace=False))
    torch.manual_seed(seed)
    cmap = CovariateMap(fam.env_id, fam.covariates, _mlp(len(fam.covariates), m * r), m, r,
                        float(fraction), train.tolist(), sim.weights_sha256)
    x = torch.cat([cmap._x(sim.units[i]) for i in train])
    y = target[:, train].permute(1, 0, 2).reshape(len(train), m * r)
    opt = torch.optim.Adam(cmap.net.parameters(), lr=lr)
    for _ in range(epochs):
        loss = (cmap.net(x) - y).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    cmap.net.eval()
    return cmap


def add_agent(sim: PersonalizedSimulator, params: Mapping[str, float], factors: torch.Tensor) -> int:
    """Append an agent with ``factors`` (M, r) as a new unit; returns its unit id."""
    fam = persim_gym.family(sim.env_id)
    full = fam.validate(params)
    f = torch.as_tensor(factors, dtype=torch.float32, device=sim.device)
    if f.shape != (sim.members, sim.model.rank):
        raise ValueError(f"factors must have shape ({sim.members}, {sim.model.rank}), got {tuple(f.shape)}")
    learned = float(unit_factors(sim).abs().max())
    largest = float(f.abs().max()) if bool(torch.isfinite(f).all()) else math.inf
    if largest > FACTOR_LIMIT * max(learned, 1.0):   # NaN, or 3e38 from a crafted map: garbage states
        raise ValueError(f"the factors for {dict(params)} reach {largest:.3g}, beyond {FACTOR_LIMIT:g} "
                         f"times the learned units' largest ({learned:.3g}); refit the covariate map "
                         f"with `persim latent fit --force`")
    row = (f - sim.model.unit_bias[:, 0]).unsqueeze(1)
    sim.model.unit_table = nn.Parameter(torch.cat([sim.model.unit_table.detach(), row], 1))
    sim.model.num_units += 1
    sim.units = [*sim.units, {k: v for k, v in full.items() if k in fam.covariates or k in params}]
    return len(sim.units) - 1


def infer_factors(sim: PersonalizedSimulator, obs: np.ndarray, action: np.ndarray,
                  next_obs: np.ndarray, steps: int = 300, lr: float = 0.05, seed: int = 0) -> torch.Tensor:
    """Fit a new agent's factor (M, r) to k of its transitions, every encoder frozen. Starts from
    the mean factor of the training units."""
    if len(obs) < 1:
        raise ValueError("at least one transition is needed")
    torch.manual_seed(seed)
    m = sim.members
    s = sim.states_tensor(obs)
    a = sim.actions_tensor(action, (len(s),))
    y = torch.as_tensor(np.asarray(next_obs), dtype=torch.float32, device=sim.device)
    u0 = unit_factors(sim).mean(1)                              # (M, r)
    u = nn.Parameter(u0.clone())
    opt = torch.optim.Adam([u], lr=lr)
    xs = sim.normalised_states(s).unsqueeze(0).expand(m, *s.shape)
    aa = a.unsqueeze(0).expand(m, *a.shape)
    target = sim.normalised_deltas(s, y).unsqueeze(0).expand(m, *s.shape)
    for p in sim.model.parameters():
        p.requires_grad_(False)
    try:
        with torch.no_grad():
            v = sim.model.g_v(xs).view(m, len(s), sim.state_dim, sim.model.rank)
            w = sim.model.action_factor(aa)
        for _ in range(steps):
            pred = torch.einsum("mbdr,mbr->mbd", v, w * u[:, None, :])
            loss = (pred - target).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        for p in sim.model.parameters():
            p.requires_grad_(True)
    return u.detach()
