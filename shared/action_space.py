"""The learner's action space: the five essential-constraint targets of an HZD gait.

Paper: Tucker et al., ICRA 2021, Table I. An action ``a`` is the vector of targets of the
essential constraints ``a - delta <= p(X) <= a + delta`` (Sec. II-C), always in this project
order::

    0 velocity_mps          average forward velocity of the torso [m/s]
    1 clearance_tau         phase tau_c at which the minimum clearance is enforced [-]
    2 min_clearance_m       minimum swing-foot clearance at tau_c (a lower bound) [m]
    3 impact_velocity_mps   vertical swing-foot velocity at impact (negative = down) [m/s]
    4 step_length_m         step length [m]

The space is configuration, not code: any bounds, discretization and parameter set can be built
with :meth:`ActionSpace.from_parameters`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]

ACTION_NAMES: tuple[str, ...] = (
    "velocity_mps",
    "clearance_tau",
    "min_clearance_m",
    "impact_velocity_mps",
    "step_length_m",
)


class ActionParameter(BaseModel):
    """One dimension of the action space."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    unit: str
    lower: float
    upper: float
    discretization: Annotated[float, Field(gt=0.0)]
    description: str = ""

    @model_validator(mode="after")
    def _check_bounds(self) -> ActionParameter:
        if not self.upper >= self.lower:
            raise ValueError(
                f"{self.name}: upper ({self.upper}) < lower ({self.lower}); swap the bounds"
            )
        return self

    @property
    def grid_values(self) -> FloatArray:
        """Grid values ``lower, lower + d, ...`` up to and including ``upper`` (shape ``(k,)``)."""
        n = int(np.floor((self.upper - self.lower) / self.discretization + 1e-9)) + 1
        return np.round(self.lower + self.discretization * np.arange(n), 12)


class ActionSpace(BaseModel):
    """Bounds, discretization, names and units of the learner's actions."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    parameters: tuple[ActionParameter, ...]

    @classmethod
    def paper_default(cls) -> ActionSpace:
        """Paper Table I: 7 x 4 x 8 x 7 x 5 = 7840 grid actions."""
        return cls.from_parameters(
            [
                ActionParameter(
                    name="velocity_mps", unit="m/s", lower=0.3, upper=0.6, discretization=0.05,
                    description="average forward velocity of the torso",
                ),
                ActionParameter(
                    name="clearance_tau", unit="-", lower=0.4, upper=0.7, discretization=0.1,
                    description="phase at which the minimum swing-foot clearance is enforced",
                ),
                ActionParameter(
                    name="min_clearance_m", unit="m", lower=0.05, upper=0.19, discretization=0.02,
                    description="minimum swing-foot clearance at clearance_tau",
                ),
                ActionParameter(
                    name="impact_velocity_mps", unit="m/s", lower=-0.8, upper=-0.2,
                    discretization=0.1,
                    description="vertical swing-foot velocity at impact (negative = downward)",
                ),
                ActionParameter(
                    name="step_length_m", unit="m", lower=0.2, upper=0.4, discretization=0.05,
                    description="step length",
                ),
            ]
        )

    @classmethod
    def from_parameters(cls, parameters: Sequence[ActionParameter]) -> ActionSpace:
        """Build a space from any parameter set (names must be unique)."""
        names = [p.name for p in parameters]
        if len(set(names)) != len(names):
            raise InputError("parameters", f"duplicate names in {names}", "give each a unique name")
        if not parameters:
            raise InputError("parameters", "empty", "give at least one parameter")
        return cls(parameters=tuple(parameters))

    # ---- geometry --------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return len(self.parameters)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def lower(self) -> FloatArray:
        """``(dim,)`` lower bounds."""
        return np.array([p.lower for p in self.parameters])

    @property
    def upper(self) -> FloatArray:
        """``(dim,)`` upper bounds."""
        return np.array([p.upper for p in self.parameters])

    @property
    def discretization(self) -> FloatArray:
        """``(dim,)`` grid spacing."""
        return np.array([p.discretization for p in self.parameters])

    @property
    def grid_shape(self) -> tuple[int, ...]:
        return tuple(len(p.grid_values) for p in self.parameters)

    @property
    def grid_size(self) -> int:
        return int(np.prod(self.grid_shape))

    def grid(self) -> FloatArray:
        """All grid actions, shape ``(grid_size, dim)``, C order (last parameter fastest)."""
        axes = [p.grid_values for p in self.parameters]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def snap(self, action: npt.ArrayLike) -> FloatArray:
        """Nearest grid action (per coordinate), shape ``(dim,)``."""
        a = self.check(action)
        k = np.round((a - self.lower) / self.discretization)
        k = np.clip(k, 0, np.array(self.grid_shape) - 1)
        return np.round(self.lower + k * self.discretization, 12)

    def is_on_grid(self, action: npt.ArrayLike, *, tol: float = 1e-9) -> bool:
        a = np.asarray(action, dtype=float)
        return bool(np.all(np.abs(self.snap(a) - a) <= tol))

    def scaled(self, action: npt.ArrayLike) -> FloatArray:
        """Action in units of the discretization (distance 1 = one grid step)."""
        return np.asarray(action, dtype=float) / self.discretization

    def normalized(self, action: npt.ArrayLike) -> FloatArray:
        """Action mapped to the unit cube ``[0, 1]^dim``; works on ``(..., dim)`` arrays."""
        span = np.where(self.upper > self.lower, self.upper - self.lower, 1.0)
        return (np.asarray(action, dtype=float) - self.lower) / span

    def contains(self, action: npt.ArrayLike, *, tol: float = 1e-9) -> bool:
        a = np.asarray(action, dtype=float)
        return bool(np.all(a >= self.lower - tol) and np.all(a <= self.upper + tol))

    def check(self, action: npt.ArrayLike, *, field: str = "action") -> FloatArray:
        """Return ``action`` as a ``(dim,)`` float array, or raise :class:`InputError`.

        The error names the offending coordinate, its bounds and the fix.
        """
        try:
            a = np.asarray(action, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise InputError(
                field, f"not a numeric vector ({exc})", f"pass {self.dim} numbers"
            ) from exc
        if a.shape != (self.dim,):
            raise InputError(
                field,
                f"has {a.size} values, expected {self.dim}",
                f"pass values for {', '.join(self.names)} in that order",
            )
        for i, p in enumerate(self.parameters):
            if not np.isfinite(a[i]):
                raise InputError(f"{field}.{p.name}", f"is {a[i]}", "pass a finite number")
            if a[i] < p.lower - 1e-9 or a[i] > p.upper + 1e-9:
                raise InputError(
                    f"{field}.{p.name}",
                    f"{a[i]:g} {p.unit} is outside [{p.lower:g}, {p.upper:g}]",
                    f"choose a value within the bounds of {p.name}",
                )
        return a

    # ---- vectorised helpers (learner) --------------------------------------------------------
    @property
    def span(self) -> FloatArray:
        """``(dim,)`` ``upper - lower`` (1 where a parameter is fixed)."""
        return np.where(self.upper > self.lower, self.upper - self.lower, 1.0)

    def from_normalized(self, unit: npt.ArrayLike) -> FloatArray:
        """Inverse of :meth:`normalized`; works on ``(..., dim)`` arrays."""
        return self.lower + np.asarray(unit, dtype=float) * self.span

    def grid_point(self, index: Sequence[int]) -> FloatArray:
        """Grid action with per-parameter grid indices ``index`` (length ``dim``)."""
        if len(index) != self.dim:
            raise InputError("index", f"has {len(index)} entries", f"pass {self.dim} indices")
        shape = self.grid_shape
        for i, (k, m) in enumerate(zip(index, shape, strict=True)):
            if not 0 <= int(k) < m:
                raise InputError(
                    f"index.{self.names[i]}", f"{k} is outside [0, {m})", "pass a grid index"
                )
        return np.round(self.lower + np.asarray(index, dtype=float) * self.discretization, 12)

    def snap_many(self, actions: npt.ArrayLike) -> FloatArray:
        """Nearest grid action of each row of ``actions`` ``(k, dim)``; returns ``(k, dim)``.

        Rows are clipped to the bounds first (no validation: use :meth:`check` for input).
        """
        a = np.atleast_2d(np.asarray(actions, dtype=float))
        k = np.round((a - self.lower) / self.discretization)
        k = np.clip(k, 0, np.array(self.grid_shape) - 1)
        return np.round(self.lower + k * self.discretization, 12)

    def grid_indices(self, actions: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Flat C-order index into :meth:`grid` of the nearest grid action of each row ``(k,)``."""
        a = np.atleast_2d(np.asarray(actions, dtype=float))
        k = np.round((a - self.lower) / self.discretization).astype(np.int64)
        k = np.clip(k, 0, np.array(self.grid_shape) - 1)
        return np.asarray(np.ravel_multi_index(tuple(k.T), self.grid_shape), dtype=np.int64)

    def random_grid_actions(
        self, rng: np.random.Generator, n: int, *, distinct: bool = True
    ) -> FloatArray:
        """``(n, dim)`` uniformly random grid actions (distinct if ``distinct``)."""
        if distinct and n > self.grid_size:
            raise InputError("n", f"{n} > {self.grid_size} grid actions", "ask for fewer")
        flat = rng.choice(self.grid_size, size=n, replace=not distinct)
        idx = np.stack(np.unravel_index(np.asarray(flat), self.grid_shape), axis=1)
        return np.round(self.lower + idx * self.discretization, 12)

    def as_dict(self, action: npt.ArrayLike) -> dict[str, float]:
        a = self.check(action)
        return {n: float(v) for n, v in zip(self.names, a, strict=True)}
