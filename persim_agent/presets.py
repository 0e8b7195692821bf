"""Paper-protocol numbers, one preset per environment (appendix D.1), overridable everywhere."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

RANK_CHOICES = (3, 5, 10, 15, 20, 30)


@dataclass(frozen=True)
class ModelPreset:
    """Architecture and training of the tensor dynamics model for one environment.

    ``state_hidden``: hidden widths of the state factor g_v; ``action_hidden``: of the action
    factor g_w for continuous actions (discrete actions use a linear layer on the one-hot).
    """

    rank: int
    state_hidden: tuple[int, ...]
    action_hidden: tuple[int, ...]
    batch_size: int
    epochs: int
    ensemble: int = 5
    lr: float = 1e-3
    lr_halve_every: int = 150
    val_fraction: float = 0.2
    patience: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def override(self, **changes: Any) -> "ModelPreset":
        """A copy with the given fields changed (``None`` values are ignored)."""
        changes = {k: v for k, v in changes.items() if v is not None}
        unknown = set(changes) - set(self.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown preset field(s) {sorted(unknown)}; known: "
                             f"{', '.join(self.__dataclass_fields__)}")
        new = replace(self, **changes)
        for name in ("rank", "batch_size", "epochs", "ensemble"):
            v = getattr(new, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not 0.0 < new.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {new.val_fraction!r}")
        if not new.lr > 0:
            raise ValueError(f"lr must be positive, got {new.lr!r}")
        return new


PRESETS: dict[str, ModelPreset] = {
    "HeteroMountainCar-v0": ModelPreset(rank=3, state_hidden=(256,), action_hidden=(),
                                        batch_size=512, epochs=300),
    "HeteroCartPole-v0": ModelPreset(rank=5, state_hidden=(256,), action_hidden=(),
                                     batch_size=64, epochs=300),
    "HeteroHalfCheetah-v0": ModelPreset(rank=15, state_hidden=(256, 256, 256, 256),
                                        action_hidden=(256, 256), batch_size=512, epochs=300),
}


def preset(env_id: str, **overrides: Any) -> ModelPreset:
    """The preset of ``env_id`` with ``overrides`` applied."""
    from persim_gym import family

    return PRESETS[family(env_id).env_id].override(**overrides)
