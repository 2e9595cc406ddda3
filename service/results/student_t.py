"""Student's t distribution at any real degree of freedom, without scipy.

Both the bands across seeds (integer df = n - 1, :mod:`service.results.aggregate`) and
Welch's test (a non-integer Welch-Satterthwaite df, :mod:`service.results.significance`)
need the t distribution.  One formula serves both: the regularised incomplete beta
function gives the tail exactly, ``P(|T| > t) = I_{df/(df+t²)}(df/2, 1/2)``, and it is
forty lines of textbook numerics (a modified-Lentz continued fraction), checked against
scipy in the tests, instead of a 40 MB dependency in every API image.  Quantiles come
from bisection on that tail.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache

#: the confidence level of every interval the service reports
CI_LEVEL = 0.95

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


@lru_cache(maxsize=4096)
def t_quantile_two_sided(df: float, level: float = CI_LEVEL) -> float:
    """The t with P(|T| <= t) = level, for any real ``df`` (Welch's), by bisection on :func:`t_two_sided_p`."""
    return central_quantile(lambda t: 1.0 - t_two_sided_p(t, df), level)


def central_quantile(central: Callable[[float], float], level: float) -> float:
    """The ``t >= 0`` with ``central(t) = level``, by bisection, for an increasing ``central``
    probability P(|T| <= t); the one inversion both the band and the Welch interval use."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    lo, hi = 0.0, 1.0
    while central(hi) < level:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if central(mid) < level:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)
