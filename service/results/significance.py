"""Welch's t-test on per-seed values: "A vs B on metric X: difference, 95 % interval, p, n".

Why Welch, and why computed here rather than with scipy or a bootstrap:

* **Seeds are few** (3-10 per method).  A percentile bootstrap at n = 3 has only ten
  distinct resamples per group and its intervals cover far less than 95 %; the t
  distribution is the right small-sample reference for means of per-seed values.
* **Variances differ between methods** (a method that never violates has almost no
  spread), so the pooled-variance t-test is wrong and Welch's is the standard fix.
* **No scipy at run time.**  Welch's test needs the t distribution at a *non-integer*
  degree of freedom (Welch-Satterthwaite); :mod:`service.results.student_t` gives it,
  and the bands across seeds use the same functions.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

from service.results.student_t import CI_LEVEL, t_quantile_two_sided, t_two_sided_p

@dataclass(frozen=True)
class Welch:
    """``mean(a) - mean(b)`` with its Welch t-test.  Fields are None where undefined."""

    n_a: int
    n_b: int
    mean_a: float | None
    mean_b: float | None
    difference: float | None
    ci_low: float | None
    ci_high: float | None
    t: float | None
    df: float | None
    p: float | None
    note: str | None = None

    def as_dict(self) -> dict[str, float | int | str | None]:
        return asdict(self)


def _t_test(diff: float, se: float, df: float, level: float) -> tuple[float, float, float, float, float]:
    """(ci_low, ci_high, t, df, p) of a difference with standard error ``se``: the part both tests share."""
    t = diff / se
    half = t_quantile_two_sided(df, level) * se
    return diff - half, diff + half, t, df, t_two_sided_p(t, df)


def _clean(values: Iterable[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def welch(a: Iterable[float | None], b: Iterable[float | None], level: float = CI_LEVEL) -> Welch:
    """Welch's two-sample t-test of ``mean(a) - mean(b)``; None and non-finite values left out.

    ``t = (m_a - m_b) / se``, ``se² = s_a²/n_a + s_b²/n_b`` (sample variances, ddof 1),
    ``df = se⁴ / ((s_a²/n_a)²/(n_a-1) + (s_b²/n_b)²/(n_b-1))``; the interval is
    ``difference ± t_{df}(0.975) · se``.  Needs n >= 2 on both sides.
    """
    xa, xb = _clean(a), _clean(b)
    na, nb = len(xa), len(xb)
    ma = sum(xa) / na if na else None
    mb = sum(xb) / nb if nb else None
    diff = ma - mb if ma is not None and mb is not None else None
    if na < 2 or nb < 2:
        return Welch(na, nb, ma, mb, diff, None, None, None, None, None, "needs at least 2 seeds on each side")
    assert ma is not None and mb is not None and diff is not None
    va = sum((x - ma) ** 2 for x in xa) / (na - 1)
    vb = sum((x - mb) ** 2 for x in xb) / (nb - 1)
    qa, qb = va / na, vb / nb
    se2 = qa + qb
    if se2 <= 0.0:  # every seed the same on both sides: the difference is what it is
        if diff == 0.0:
            return Welch(na, nb, ma, mb, diff, diff, diff, None, None, None, "the same constant on both sides: no test")
        return Welch(na, nb, ma, mb, diff, diff, diff, None, None, 0.0, "no spread across seeds on either side: p = 0")
    df = se2 * se2 / (qa * qa / (na - 1) + qb * qb / (nb - 1))
    return Welch(na, nb, ma, mb, diff, *_t_test(diff, math.sqrt(se2), df, level))


@dataclass(frozen=True)
class Paired:
    """``mean(a_s - b_s)`` over the seeds ``s`` both sides have, with its paired t-test.  None where undefined."""

    n: int
    mean_a: float | None
    mean_b: float | None
    difference: float | None
    ci_low: float | None
    ci_high: float | None
    t: float | None
    df: float | None
    p: float | None
    note: str | None = None

    def as_dict(self) -> dict[str, float | int | str | None]:
        return asdict(self)


def paired(a: Mapping[int, float | None], b: Mapping[int, float | None], level: float = CI_LEVEL) -> Paired:
    """The paired t-test by seed: a one-sample t-test of the per-seed differences ``a[s] - b[s]``.

    Why pair: a run's episodes are decided by its seed alone (``casrl.run.build_schedule``),
    so two methods with the same episode schedule face the same disturbances and start
    states at the same seed.  Much of the spread across seeds is how hard that seed's
    draws are, and it is shared; the differences remove it.  Seeds missing on either side
    (or non-finite) are left out.  Needs 2 shared seeds.
    """
    shared = sorted(s for s in set(a) & set(b) if _clean([a[s]]) and _clean([b[s]]))
    xa, xb = [float(a[s]) for s in shared], [float(b[s]) for s in shared]  # type: ignore[arg-type]
    n = len(shared)
    if n == 0:
        return Paired(0, None, None, None, None, None, None, None, None, "no seed on both sides")
    ma, mb = sum(xa) / n, sum(xb) / n
    d = [x - y for x, y in zip(xa, xb)]
    diff = sum(d) / n
    if n < 2:
        return Paired(n, ma, mb, diff, None, None, None, None, None, "needs at least 2 seeds that both sides have")
    var = sum((x - diff) ** 2 for x in d) / (n - 1)
    if var <= 0.0:
        if diff == 0.0:
            return Paired(n, ma, mb, diff, diff, diff, None, None, None, "the same difference at every seed: zero")
        return Paired(n, ma, mb, diff, diff, diff, None, None, 0.0, "the same difference at every seed: p = 0")
    return Paired(n, ma, mb, diff, *_t_test(diff, math.sqrt(var / n), float(n - 1), level))


__all__ = ["Paired", "Welch", "paired", "welch"]
