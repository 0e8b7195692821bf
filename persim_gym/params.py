"""Physics parameters: one declaration per parameter, read by everything else.

A :class:`Param` holds a parameter's name, default, training range (where agents of the offline
datasets are sampled), physically valid range (what an environment accepts at all) and a line of
documentation. Validation, agent sampling, the CLI's help and the datasets' metadata all read it.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


class OutOfTrainingRangeWarning(UserWarning):
    """A parameter is physically valid but outside the range the datasets were sampled from."""


@dataclass(frozen=True)
class Param:
    """Declaration of one physics parameter.

    ``valid_low`` is exclusive when ``low_exclusive`` (e.g. a length must be > 0); ``valid_high``
    is inclusive. A parameter whose training range is a single point is held fixed in the datasets.
    """

    name: str
    default: float
    train_low: float
    train_high: float
    valid_low: float
    valid_high: float
    doc: str
    low_exclusive: bool = False

    @property
    def varied(self) -> bool:
        """True when agents differ in this parameter (a covariate of the datasets)."""
        return self.train_low < self.train_high

    def valid_range_str(self) -> str:
        left = "(" if self.low_exclusive else "["
        return f"{left}{self.valid_low:g}, {self.valid_high:g}]"

    def train_range_str(self) -> str:
        return f"[{self.train_low:g}, {self.train_high:g}]"

    def check(self, value: object, env_id: str = "") -> float:
        """Return ``value`` as a Python float, or raise naming the parameter, value and range."""
        where = f" of {env_id}" if env_id else ""
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise TypeError(
                f"parameter {self.name!r}{where} must be a real number in "
                f"{self.valid_range_str()}, got {value!r} of type {type(value).__name__}"
            )
        try:
            x = float(value)
        except OverflowError:   # an int beyond float's range, 10**400 say
            x = math.inf
        too_low = x <= self.valid_low if self.low_exclusive else x < self.valid_low
        if not math.isfinite(x) or too_low or x > self.valid_high:
            raise ValueError(
                f"parameter {self.name!r}{where} must be finite and in the physically valid range "
                f"{self.valid_range_str()}, got {repr(value)[:40]}{'...' if len(repr(value)) > 40 else ''}"
            )
        if not self.train_low <= x <= self.train_high:
            warnings.warn(
                f"parameter {self.name!r}{where} = {x:g} is outside the training range "
                f"{self.train_range_str()}: the offline datasets hold no agent like this",
                OutOfTrainingRangeWarning,
                stacklevel=4,
            )
        return x


def validate(
    declarations: Sequence[Param], values: Mapping[str, object], env_id: str = ""
) -> dict[str, float]:
    """Check ``values`` against ``declarations``; return all parameters, defaults filled in."""
    by_name = {p.name: p for p in declarations}
    unknown = [k for k in values if k not in by_name]
    if unknown:
        where = f" for {env_id}" if env_id else ""
        raise ValueError(
            f"unknown parameter {unknown[0]!r}{where} (value {values[unknown[0]]!r}); "
            f"known parameters: {', '.join(by_name)}"
        )
    return {p.name: p.check(values.get(p.name, p.default), env_id) for p in declarations}


def validate_batch(
    declarations: Sequence[Param], values: Mapping[str, object], num_envs: int, env_id: str = ""
) -> dict[str, np.ndarray]:
    """Like :func:`validate` for ``num_envs`` agents: each value a scalar or a sequence of length
    ``num_envs``. Returns one float64 array of shape ``(num_envs,)`` per parameter."""
    columns: dict[str, list[object]] = {}
    for name, value in values.items():
        if isinstance(value, (str, bytes)) or not np.ndim(value):
            columns[name] = [value] * num_envs
            continue
        seq = list(np.asarray(value, dtype=object).ravel()) if np.ndim(value) == 1 else None
        if seq is None or len(seq) != num_envs:
            raise ValueError(
                f"parameter {name!r}{' of ' + env_id if env_id else ''} must be a scalar or a "
                f"sequence of num_envs={num_envs} values, got shape {np.shape(value)}"
            )
        columns[name] = seq
    rows = [validate(declarations, {k: v[i] for k, v in columns.items()}, env_id)
            for i in range(num_envs)]
    return {p.name: np.array([r[p.name] for r in rows], dtype=np.float64) for p in declarations}
