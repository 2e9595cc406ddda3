"""Welch's t-test on per-seed values: "A vs B on metric X: difference, 95 % interval, p, n".

Why Welch, and why computed here rather than with scipy or a bootstrap:

* **Seeds are few** (3-10 per method).  A percentile bootstrap at n = 3 has only ten
  distinct resamples per group and its intervals cover far less than 95 %; the t
  distribution is the right small-sample reference for means of per-seed values.
* **Variances differ between methods** (a method that never violates has almost no
  spread), so the pooled-variance t-test is wrong and Welch's is the standard fix.
* **No scipy at run time.**  The service already computes its Student-t bands without
  scipy (:mod:`service.results.aggregate`); Welch's test needs the t distribution at a
  *non-integer* degree of freedom (Welch-Satterthwaite), which the regularised
  incomplete beta function gives exactly: ``P(|T| > t) = I_{df/(df+t²)}(df/2, 1/2)``.
  That is forty lines of textbook numerics (a Lentz continued fraction), checked
  against scipy in the tests, instead of a 40 MB dependency in every API image.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

from service.results.aggregate import CI_LEVEL, central_quantile

_EPS = 1e-15
_TINY = 1e-300


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz)."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > _TINY else _TINY)
        c = 1.0 + aa / c
        c = c if abs(c) > _TINY else _TINY
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > _TINY else _TINY)
        c = 1.0 + aa / c
        c = c if abs(c) > _TINY else _TINY
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b) for a, b > 0 and 0 <= x <= 1."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must be in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    front = math.exp(log_front)
    if x < (a + 1.0) / (a + b + 2.0):  # the fraction converges fast on this side
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_two_sided_p(t: float, df: float) -> float:
    """P(|T| >= |t|) for Student's t with ``df`` > 0 degrees of freedom (any real df)."""
    if df <= 0:
        raise ValueError(f"degrees of freedom must be > 0, got {df}")
    if math.isinf(t):
        return 0.0
    return min(1.0, betainc(df / 2.0, 0.5, df / (df + t * t)))


def t_quantile_two_sided(df: float, level: float = CI_LEVEL) -> float:
    """The t with P(|T| <= t) = level, for any real ``df`` (Welch's), by bisection on :func:`t_two_sided_p`."""
    return central_quantile(lambda t: 1.0 - t_two_sided_p(t, df), level)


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
    se = math.sqrt(se2)
    df = se2 * se2 / (qa * qa / (na - 1) + qb * qb / (nb - 1))
    t = diff / se
    half = t_quantile_two_sided(df, level) * se
    return Welch(na, nb, ma, mb, diff, diff - half, diff + half, t, df, t_two_sided_p(t, df))


__all__ = ["Welch", "betainc", "t_quantile_two_sided", "t_two_sided_p", "welch"]
