"""Disturbance spaces: the hidden simulator parameters that make a task non-stationary.

The paper pretrains in a nominal simulator (``T_pre``: every parameter at its nominal
value), adapts while the parameters are re-drawn uniformly at the start of every
episode (``T_adapt``), and finally evaluates on a grid spanning ``T_adapt`` (the
heatmaps).  One object describes all three uses so that the environment, the
training loop and the service agree on names, ranges and cell identifiers.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["CARTPOLE_SPACE", "DisturbanceSpace", "GridCell", "ParamRange"]


@dataclass(frozen=True)
class ParamRange:
    """One hidden parameter: its ``T_adapt`` range ``[low, high]`` and its ``T_pre`` value."""

    name: str
    low: float
    high: float
    nominal: float
    unit: str = ""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"parameter name must be a non-empty string, got {self.name!r}")
        values = (self.low, self.high, self.nominal)
        if not all(math.isfinite(float(v)) for v in values):
            raise ValueError(f"{self.name}: low/high/nominal must be finite, got {values}")
        if not self.low < self.high:
            raise ValueError(f"{self.name}: need low < high, got [{self.low}, {self.high}]")
        if not self.low <= self.nominal <= self.high:
            raise ValueError(
                f"{self.name}: nominal {self.nominal} outside [{self.low}, {self.high}]"
            )


@dataclass(frozen=True)
class GridCell:
    """One evaluation point of a grid over the disturbance space.

    ``cell`` is the index form ``"i-j-k"``: one integer per parameter of the space, in
    the space's name order (axes held at nominal have index 0).  Indices rather than
    formatted values keep the id short, exact, and stable under float formatting, and
    they map directly onto a heatmap's rows and columns.
    """

    cell: str
    index: tuple[int, ...]
    params: dict[str, float]


class DisturbanceSpace:
    """An ordered box of hidden parameters with nominal values."""

    def __init__(self, params: Sequence[ParamRange]) -> None:
        params = tuple(params)
        if not params:
            raise ValueError("a disturbance space needs at least one parameter")
        names = [p.name for p in params]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate parameter names: {names}")
        self._params: tuple[ParamRange, ...] = params
        self._by_name: dict[str, ParamRange] = {p.name: p for p in params}

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self._params)

    @property
    def params(self) -> tuple[ParamRange, ...]:
        return self._params

    def __getitem__(self, name: str) -> ParamRange:
        return self._by_name[name]

    def __repr__(self) -> str:
        inner = ", ".join(f"{p.name}=[{p.low}, {p.high}] ({p.nominal})" for p in self._params)
        return f"DisturbanceSpace({inner})"

    def nominal(self) -> dict[str, float]:
        """``T_pre``: every parameter at its nominal value."""
        return {p.name: float(p.nominal) for p in self._params}

    def sample(self, rng: np.random.Generator) -> dict[str, float]:
        """``T_adapt``: each parameter independently uniform on ``[low, high]``.

        One ``rng.uniform`` call per parameter in name order, so a seeded generator
        reproduces the same sequence of episodes' parameters.
        """
        return {p.name: float(rng.uniform(p.low, p.high)) for p in self._params}

    def grid(
        self,
        size: int | Mapping[str, int] = 5,
        axes: Sequence[str] | None = None,
    ) -> list[GridCell]:
        """Evenly spaced evaluation cells spanning ``[low, high]`` on the chosen axes.

        * ``size`` an int: every axis in ``axes`` (default: all) gets that many points.
        * ``size`` a mapping ``{name: n}``: per-axis sizes; the mapping's keys are the
          axes (``axes``, if also given, must name the same set).
        * Axes not varied are held at their nominal value.  An axis of size 1 is also
          held at nominal: a one-point "range" is most naturally the nominal point.

        Points include both ends (``np.linspace``); cells are ordered with the last
        parameter varying fastest.
        """
        sizes = self._resolve_sizes(size, axes)
        values: list[list[float]] = []
        for p in self._params:
            n = sizes.get(p.name, 1)
            if n == 1:
                values.append([float(p.nominal)])
            else:
                values.append([float(v) for v in np.linspace(p.low, p.high, n)])
        cells: list[GridCell] = []
        for index in itertools.product(*(range(len(v)) for v in values)):
            params = {name: values[k][i] for k, (name, i) in enumerate(zip(self.names, index))}
            cells.append(GridCell(cell="-".join(str(i) for i in index), index=tuple(index), params=params))
        return cells

    def _resolve_sizes(
        self, size: int | Mapping[str, int], axes: Sequence[str] | None
    ) -> dict[str, int]:
        if isinstance(axes, str):
            raise ValueError(f"axes must be a sequence of names, not the string {axes!r}")
        if axes is not None:
            axes = list(axes)
            if not axes:
                raise ValueError("axes must name at least one parameter")
            if len(set(axes)) != len(axes):
                raise ValueError(f"duplicate axes: {axes}")
            self._check_known(axes, what="axis")
        if isinstance(size, Mapping):
            if not size:
                raise ValueError("size mapping must name at least one axis")
            self._check_known(size.keys(), what="axis")
            if axes is not None and set(axes) != set(size.keys()):
                raise ValueError(
                    f"axes {sorted(axes)} disagree with the size mapping's keys {sorted(size)}"
                )
            sizes = {str(k): self._check_size(v, k) for k, v in size.items()}
        else:
            n = self._check_size(size, None)
            sizes = {name: n for name in (axes if axes is not None else self.names)}
        return sizes

    @staticmethod
    def _check_size(n: object, name: str | None) -> int:
        where = f" for axis {name!r}" if name is not None else ""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ValueError(f"grid size{where} must be an integer >= 1, got {n!r}")
        if int(n) < 1:
            raise ValueError(f"grid size{where} must be >= 1, got {n}")
        return int(n)

    def _check_known(self, names: object, what: str) -> None:
        unknown = [n for n in names if n not in self._by_name]  # type: ignore[union-attr]
        if unknown:
            raise ValueError(f"unknown {what} name(s) {unknown}; known: {list(self.names)}")

    def validate(self, params: Mapping[str, float] | None) -> dict[str, float]:
        """A full, checked parameter dict: missing names take the nominal value.

        Accepts any finite value inside the ``T_adapt`` box ``[low, high]`` (bounds
        inclusive); rejects unknown names and anything outside, because a simulator
        run outside the documented range would silently leave the paper's setting.
        """
        if params is None:
            return self.nominal()
        if not isinstance(params, Mapping):
            raise ValueError(f"params must be a mapping of name -> value, got {type(params).__name__}")
        self._check_known(params.keys(), what="parameter")
        out = self.nominal()
        for name, value in params.items():
            p = self._by_name[name]
            try:
                v = float(value)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name}: value {value!r} is not a number") from exc
            if not math.isfinite(v):
                raise ValueError(f"{name}: value {v} is not finite")
            if not p.low <= v <= p.high:
                raise ValueError(f"{name}={v} outside its range [{p.low}, {p.high}] {p.unit}".rstrip())
            out[name] = v
        return out

    def to_dict(self) -> dict:
        """A JSON-able description (names, ranges, nominal values, units)."""
        return {
            "params": [
                {
                    "name": p.name,
                    "low": float(p.low),
                    "high": float(p.high),
                    "nominal": float(p.nominal),
                    "unit": p.unit,
                }
                for p in self._params
            ]
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> DisturbanceSpace:
        """Inverse of :meth:`to_dict`."""
        return cls([ParamRange(**dict(p)) for p in data["params"]])


#: The paper's table for cart-pole: T_pre l = p_m = c_m = 0.6; T_adapt each ~ U[0.2, 1.0].
CARTPOLE_SPACE = DisturbanceSpace(
    [
        ParamRange("l", 0.2, 1.0, 0.6, "m"),
        ParamRange("p_m", 0.2, 1.0, 0.6, "kg"),
        ParamRange("c_m", 0.2, 1.0, 0.6, "kg"),
    ]
)
