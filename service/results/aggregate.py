"""Aggregation maths over metric values: means across seeds, spreads and confidence bands.

Everything here is pure (numpy in, numbers out) so that it can be checked against
values worked out by hand, and so that the HTTP layer, the figures and the CLI report
the same numbers.

Conventions, stated once:

* **Unit of replication is the seed** (one job).  Episodes of one job are not independent
  samples of the method's performance, so spreads and bands are always across seeds.
* **std** is the sample standard deviation across seeds (``ddof=1``); null when n < 2.
* **ci** is the 95 % two-sided Student-t interval for the mean across seeds,
  ``mean ± t(0.975, n-1) · std / sqrt(n)``: seeds are few (3-10), where a normal
  interval would be too narrow.  Null when n < 2.
* **Missing values** (an episode a seed has not reached, a failed job that stopped early,
  a non-finite value stored as NULL) are left out: each episode's n counts the seeds that
  have a value there, and every statistic is computed over those seeds only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np

from service.core.types import finite_or_none
from service.results.student_t import CI_LEVEL, t_quantile_two_sided

CI_KIND = (
    "95% two-sided Student-t interval for the mean across seeds: "
    "mean ± t(0.975, n-1)·std/√n with the sample std (ddof=1); null where n < 2"
)


# ----------------------------------------------------------------------------- Student t
def t_critical(df: int, level: float = CI_LEVEL) -> float:
    """The two-sided critical value t with P(|T| <= t) = level, for the band across ``df + 1`` seeds."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    return t_quantile_two_sided(float(df), level)


# ----------------------------------------------------------------------------- one set of seeds
@dataclass(frozen=True)
class Spread:
    """A statistic across seeds: n, mean, sample std and the Student-t band for the mean."""

    n: int
    mean: float | None
    std: float | None
    ci_low: float | None
    ci_high: float | None

    def as_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def spread(values: Iterable[float | None], level: float = CI_LEVEL) -> Spread:
    """Spread of per-seed values; None and non-finite values are left out."""
    xs = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = int(xs.size)
    if n == 0:
        return Spread(0, None, None, None, None)
    mean = float(xs.mean())
    if n == 1:
        return Spread(1, mean, None, None, None)
    std = float(xs.std(ddof=1))
    half = t_critical(n - 1, level) * std / math.sqrt(n)
    return Spread(n, mean, std, mean - half, mean + half)


# ----------------------------------------------------------------------------- curves
@dataclass(frozen=True)
class Band:
    """Per-column statistics of a (seeds x episodes) matrix with NaN for missing values."""

    n: np.ndarray  # int, seeds with a value
    mean: np.ndarray  # NaN where n == 0
    std: np.ndarray  # NaN where n < 2
    ci_low: np.ndarray
    ci_high: np.ndarray


def band(matrix: np.ndarray, level: float = CI_LEVEL) -> Band:
    """Mean, std and Student-t band of each column over the rows (seeds) that have a value."""
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2:
        raise ValueError(f"need a (seeds, episodes) matrix, got shape {m.shape}")
    ok = np.isfinite(m)
    n = ok.sum(axis=0)
    total = np.where(ok, m, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, total / np.maximum(n, 1), np.nan)
        dev = np.where(ok, m - mean, 0.0)
        var = (dev * dev).sum(axis=0) / np.maximum(n - 1, 1)
        std = np.where(n > 1, np.sqrt(var), np.nan)
        crit = np.array([t_critical(int(k) - 1, level) if k > 1 else np.nan for k in n], dtype=float)
        half = crit * std / np.sqrt(np.maximum(n, 1))
    return Band(n=n.astype(int), mean=mean, std=std, ci_low=mean - half, ci_high=mean + half)


def seed_matrix(rows: np.ndarray, cols: np.ndarray, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Scatter ``values`` into a NaN-filled (seeds, episodes) matrix at (rows, cols)."""
    out = np.full(shape, np.nan)
    if len(values):
        out[np.asarray(rows, dtype=int), np.asarray(cols, dtype=int)] = values
    return out


def complete_through(n: np.ndarray, expected: int) -> int:
    """The last episode index up to which all ``expected`` seeds have a value (-1 if none)."""
    full = np.asarray(n) >= expected
    if expected <= 0 or not full.size or not full[0]:
        return -1
    gaps = np.flatnonzero(~full)
    return int(gaps[0] - 1) if gaps.size else int(full.size - 1)


def tolist(a: np.ndarray, digits: int | None = None) -> list[float | None]:
    """JSON-ready: NaN -> None (JSON has no NaN)."""
    a = np.asarray(a, dtype=float)
    if digits is not None:
        a = np.round(a, digits)
    return [finite_or_none(v) for v in a.tolist()]


# ----------------------------------------------------------------------------- windows
def window_size(planned: int, fraction: float) -> int:
    """Episodes in an early/final window: ``ceil(fraction · planned)``, at least 1."""
    if planned <= 0:
        return 0
    return max(1, math.ceil(fraction * planned - 1e-9))


def row_means(matrix: np.ndarray, start: int, stop: int) -> np.ndarray:
    """Each seed's mean over episodes ``[start, stop)`` it has a value for (NaN if none)."""
    part = np.asarray(matrix, dtype=float)[:, max(0, start) : max(0, stop)]
    ok = np.isfinite(part)
    count = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.where(ok, part, 0.0).sum(axis=1) / np.maximum(count, 1), np.nan)


# ----------------------------------------------------------------------------- grids
def cell_means(
    cell_codes: np.ndarray, seed_rows: np.ndarray, values: np.ndarray, n_cells: int, n_seeds: int
) -> np.ndarray:
    """(seeds, cells) matrix: each seed's mean over its episodes in a cell (NaN if none).

    A grid evaluates each cell ``episodes_per_cell`` times per seed; those episodes are
    averaged first, so every seed weighs the same in the across-seed statistics.
    """
    total = np.zeros((n_seeds, n_cells))
    count = np.zeros((n_seeds, n_cells))
    ok = np.isfinite(values)
    np.add.at(total, (seed_rows[ok], cell_codes[ok]), values[ok])
    np.add.at(count, (seed_rows[ok], cell_codes[ok]), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1.0), np.nan)
