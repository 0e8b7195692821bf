"""The tensor dynamics model: an ensemble of M low-rank models stacked along a member dimension.

For unit n, state s and action a, member m predicts the normalised state change

    delta[d] = sum_r u[n, r] * w[a, r] * v[s, d, r]

with the agent factor u = g_u(n) (an embedding plus a bias), the state factor v = g_v(s) (an MLP
with D*r outputs) and the action factor w = g_w(a) (a linear layer on the one-hot action, or an
MLP for continuous actions). The pooled baseline drops the agent factor (u = 1): the same
networks, one model for all units. Every layer holds all members' weights as one tensor, so a
forward pass is a handful of batched matmuls whatever M is.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

from persim_core.files import check_memory


_ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": torch.relu_, "swish": torch.nn.functional.silu}


def relu_(x: torch.Tensor) -> torch.Tensor:
    """In-place relu; for bfloat16 on the int16 view of its bits (the sign bit is int16's, so
    clamping at 0 zeroes exactly the negative numbers), which this CPU runs about 5x faster
    than ``torch.relu_`` on bfloat16 (``benchmarks/bench_frozen_ops.py``)."""
    if x.dtype == torch.bfloat16:
        x.view(torch.int16).clamp_min_(0)
        return x
    return torch.relu_(x)


#: rows per member of one pass of the action factor's network (frozen): a planner's whole batch
#: of sequences x horizon comes in slices of this many, each member's activations (1 MB in bf16)
#: small enough to stay in cache (32,250 rows: 133-228 ms in one pass, 70-97 ms in slices)
FACTOR_ROWS = 2048


def _padded_rank(state_dim: int, rank: int) -> int:
    """The smallest rank >= ``rank`` whose ``state_dim * rank`` outputs are a multiple of 16:
    matmuls of such widths run on this CPU's vector units without a ragged tail (HalfCheetah's
    18 x 15 = 270 outputs cost 1.4-1.6x the time of 18 x 16 = 288, ``benchmarks/bench_frozen_ops.py``).
    The extra components carry zero weights, so the model's output is unchanged."""
    while (state_dim * rank) % 16:
        rank += 1
    return rank


class EnsembleLinear(nn.Module):
    """``M`` independent linear layers applied as one batched matmul: (M, B, i) -> (M, B, o)."""

    def __init__(self, members: int, in_features: int, out_features: int, generator: torch.Generator):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default (Kaiming-uniform, a=sqrt(5))
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(
            -bound, bound, generator=generator))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(
            -bound, bound, generator=generator))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """``M`` independent MLPs; ``activation`` ``"relu"`` (the tensor model's) or ``"swish"``
    (CaDM's) between layers."""

    def __init__(self, members: int, sizes: Sequence[int], generator: torch.Generator,
                 activation: str = "relu"):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(_ACTIVATIONS)}, got {activation!r}")
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b, generator)
                                    for a, b in zip(sizes[:-1], sizes[1:]))
        self.act = _ACTIVATIONS[activation]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(M, B, i) -> (M, B, o)."""
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = self.act(x)  # relu in place: the matmul output is not needed again
        return x

    def frozen(self, dtype: torch.dtype) -> Callable[[torch.Tensor], torch.Tensor]:
        """An inference-only copy in ``dtype``, weights cast once: (M, B, i) -> (M, B, o) in
        ``dtype``, for planners that call the network many times per decision (autocast would
        cast every weight again at every call)."""
        layers = [(la.weight.detach().to(dtype), la.bias.detach().to(dtype)) for la in self.layers]
        act = relu_ if self.act is torch.relu_ else self.act
        return lambda x: _run_frozen(layers, x, act)


def _run_frozen(layers: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor,
                act: Callable[[torch.Tensor], torch.Tensor] = relu_) -> torch.Tensor:
    """Frozen ``(weight, bias)`` layers on (M, B, i); each layer's input is cast to its weights'
    dtype (the activation runs after the cast, on the next layer's dtype)."""
    for i, (w, b) in enumerate(layers):
        x = torch.baddbmm(b, x.to(w.dtype), w)
        if i < len(layers) - 1:
            x = act(x.to(layers[i + 1][0].dtype))
    return x


def parameters_per_member(num_units: int, state_dim: int, rank: int, state_hidden: Sequence[int],
                          num_actions: int | None = None, action_dim: int | None = None,
                          action_hidden: Sequence[int] = ()) -> int:
    """The weights one member of a :class:`TensorDynamicsModel` of these sizes has (biases aside)."""
    sizes = [state_dim, *state_hidden, state_dim * rank]
    params = sum(a * b for a, b in zip(sizes, sizes[1:])) + (num_units + (num_actions or 0)) * rank
    if action_dim:
        params += sum(a * b for a, b in zip([action_dim, *action_hidden, rank], [*action_hidden, rank]))
    return params


class TensorDynamicsModel(nn.Module):
    """Ensemble of ``members`` tensor models over ``num_units`` agents.

    ``forward(unit, state, action)`` takes normalised states of shape (M, B, D) (each member its
    own batch, or the same one repeated), unit ids (M, B) and actions (M, B) for discrete or
    (M, B, A) for continuous spaces, and returns normalised deltas (M, B, D).
    """

    def __init__(self, num_units: int, state_dim: int, rank: int, state_hidden: Sequence[int],
                 num_actions: int | None = None, action_dim: int | None = None,
                 action_hidden: Sequence[int] = (), members: int = 5, pooled: bool = False,
                 seed: int = 0):
        super().__init__()
        if (num_actions is None) == (action_dim is None):
            raise ValueError("give exactly one of num_actions (discrete) or action_dim (continuous)")
        params = parameters_per_member(num_units, state_dim, rank, state_hidden, num_actions, action_dim,
                                       action_hidden)
        # weights, gradients and Adam's two moments
        check_memory("network", f"(rank {rank}, state_hidden {list(state_hidden)}, action_hidden "
                     f"{list(action_hidden)}, {members} members, {num_units} units)", 16 * members * params)
        g = torch.Generator().manual_seed(seed)
        self.num_units, self.state_dim, self.rank, self.members = num_units, state_dim, rank, members
        self.pooled, self.discrete = pooled, num_actions is not None
        self.g_v = EnsembleMLP(members, [state_dim, *state_hidden, state_dim * rank], g)
        if self.discrete:
            self.action_table = nn.Parameter(torch.randn(members, num_actions, rank, generator=g))
        else:
            self.g_w = EnsembleMLP(members, [action_dim, *action_hidden, rank], g)
        if not pooled:
            # starts near the pooled model (u ~ 1) and lets each unit move away from it
            self.unit_table = nn.Parameter(0.1 * torch.randn(members, num_units, rank, generator=g))
            self.unit_bias = nn.Parameter(torch.ones(members, 1, rank))

    def agent_factor(self, unit: torch.Tensor) -> torch.Tensor:
        """u for unit ids of shape (M, B) -> (M, B, r)."""
        idx = unit.unsqueeze(-1).expand(*unit.shape, self.rank)
        return torch.gather(self.unit_table, 1, idx) + self.unit_bias

    def action_factor(self, action: torch.Tensor) -> torch.Tensor:
        if self.discrete:
            idx = action.long().unsqueeze(-1).expand(*action.shape, self.rank)
            return torch.gather(self.action_table, 1, idx)
        return self.g_w(action)

    def factors(self, unit: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The product u * w of agent and action factors, (M, B) ids and actions -> (M, B, r):
        independent of the state, so a planner can compute it for a whole horizon at once."""
        uw = self.action_factor(action)
        return uw if self.pooled else uw * self.agent_factor(unit)

    def combine(self, state: torch.Tensor, uw: torch.Tensor) -> torch.Tensor:
        """Normalised deltas (M, B, D) from states (M, B, D) and :meth:`factors` (M, B, r)."""
        m, b, d = state.shape
        v = self.g_v(state).view(m, b, d, self.rank)
        return torch.einsum("mbdr,mbr->mbd", v, uw)

    def forward(self, unit: torch.Tensor, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.combine(state, self.factors(unit, action))

    @torch.no_grad()
    def frozen(self, dtype: torch.dtype = torch.float32, state_mean: torch.Tensor | None = None,
               state_std: torch.Tensor | None = None, delta_scale: torch.Tensor | None = None
               ) -> tuple[Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
                          Callable[[torch.Tensor, torch.Tensor], torch.Tensor]]:
        """Inference-only ``(factors, combine)``, weights cast to ``dtype`` once (a planner's hot
        path): ``factors(unit, action)`` gives u * w as float32, ``combine(state, uw)`` float32
        deltas, as :meth:`factors` and :meth:`combine` do. ``state_mean``/``state_std`` (D,) fold
        the input normalisation into the first layer (``combine`` then takes raw states) and
        ``delta_scale`` (D,) scales the output. The first layer (D inputs) and the final
        contraction with u * w run in float32, where small products are cheapest; the rank is
        padded with zero components to :func:`_padded_rank` (``uw`` is that wide). Later training
        does not reach a frozen copy."""
        d, r = self.state_dim, self.rank
        rp = _padded_rank(d, r)
        pad = lambda t: torch.nn.functional.pad(t, (0, rp - r))  # noqa: E731  (zero components)
        layers = [(la.weight.detach(), la.bias.detach()) for la in self.g_v.layers]
        if state_mean is not None:                  # (x - mean) / std @ W + b
            w0, b0 = layers[0]
            layers[0] = (w0 / state_std.view(1, d, 1),
                         b0 - torch.einsum("d,mdo->mo", state_mean / state_std, w0).unsqueeze(1))
        w, b = layers[-1]                           # output column j = d * r + q
        if delta_scale is not None:
            col = delta_scale.repeat_interleave(r)
            w, b = w * col, b * col
        layers[-1] = (pad(w.unflatten(-1, (d, r))).flatten(-2), pad(b.unflatten(-1, (d, r))).flatten(-2))
        layers = layers[:1] + [(w.to(dtype), b.to(dtype)) for w, b in layers[1:]]
        if self.discrete:
            table = pad(self.action_table.detach())
        else:
            g_w = [(la.weight.detach().to(dtype), la.bias.detach().to(dtype)) for la in self.g_w.layers]
            g_w[-1] = (pad(g_w[-1][0]), pad(g_w[-1][1]))
        units = None if self.pooled else pad(self.unit_table.detach() + self.unit_bias.detach())

        def factors(unit: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            if action.shape[1] > FACTOR_ROWS:        # in slices whose activations stay in cache
                return torch.cat([factors(u, a) for u, a in zip(unit.split(FACTOR_ROWS, 1),
                                                                action.split(FACTOR_ROWS, 1))], 1)
            if self.discrete:
                uw = torch.gather(table, 1, action.long().unsqueeze(-1).expand(*action.shape, rp))
            else:
                uw = _run_frozen(g_w, action).float()
            if units is None:
                return uw
            return uw * torch.gather(units, 1, unit.unsqueeze(-1).expand(*unit.shape, rp))

        def combine(state: torch.Tensor, uw: torch.Tensor) -> torch.Tensor:
            m, b, _ = state.shape
            x = _run_frozen(layers, state).float().view(m * b, d, rp)
            return torch.bmm(x, uw.reshape(m * b, rp, 1)).view(m, b, d)
        return factors, combine
