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
from dataclasses import asdict, dataclass, field
from typing import TypedDict

from service.results.student_t import CI_LEVEL, t_quantile_two_sided, t_two_sided_p

@dataclass(frozen=True)
class _Difference:
    """What both tests answer: the two means, ``difference`` with its interval, t, df and p;
    None where undefined, and ``note`` saying why."""

    mean_a: float | None
    mean_b: float | None
    difference: float | None
    ci_low: float | None = None
    ci_high: float | None = None
    t: float | None = None
    df: float | None = None
    p: float | None = None
    note: str | None = None

    def as_dict(self) -> dict[str, float | int | str | None]:
        """The sample sizes first, then the test, as the API has always listed them."""
        d = asdict(self)
        sizes = {k: d.pop(k) for k in ("n", "n_a", "n_b") if k in d}
        return {**sizes, **d}


@dataclass(frozen=True)
class Welch(_Difference):
    """``mean(a) - mean(b)`` with its Welch t-test."""

    n_a: int = field(kw_only=True)
    n_b: int = field(kw_only=True)


@dataclass(frozen=True)
class Paired(_Difference):
    """``mean(a_s - b_s)`` over the seeds ``s`` both sides have, with its paired t-test."""

    n: int = field(kw_only=True)


class _Tested(TypedDict, total=False):
    ci_low: float
    ci_high: float
    t: float
    df: float
    p: float | None
    note: str


def _tested(diff: float, se2: float, df: float, level: float, *, no_test: str, exact: str) -> _Tested:
    """The interval, t, df and p of a difference with squared standard error ``se2``: the part both tests share.

    With no spread at all the difference is what it is: its interval is the point, and p is
    0 (``exact``) unless the difference is 0 too, where there is nothing to test (``no_test``).
    """
    if se2 <= 0.0:
        return {"ci_low": diff, "ci_high": diff, "p": None if diff == 0.0 else 0.0, "note": no_test if diff == 0.0 else exact}
    se = math.sqrt(se2)
    t = diff / se
    half = t_quantile_two_sided(df, level) * se
    return {"ci_low": diff - half, "ci_high": diff + half, "t": t, "df": df, "p": t_two_sided_p(t, df)}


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
        return Welch(ma, mb, diff, note="needs at least 2 seeds on each side", n_a=na, n_b=nb)
    assert ma is not None and mb is not None and diff is not None
    va = sum((x - ma) ** 2 for x in xa) / (na - 1)
    vb = sum((x - mb) ** 2 for x in xb) / (nb - 1)
    qa, qb = va / na, vb / nb
    se2 = qa + qb
    df = se2 * se2 / (qa * qa / (na - 1) + qb * qb / (nb - 1)) if se2 > 0.0 else math.nan  # unused without spread
    return Welch(ma, mb, diff, n_a=na, n_b=nb, **_tested(
        diff, se2, df, level, no_test="the same constant on both sides: no test",
        exact="no spread across seeds on either side: p = 0"))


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
        return Paired(None, None, None, note="no seed on both sides", n=0)
    ma, mb = sum(xa) / n, sum(xb) / n
    d = [x - y for x, y in zip(xa, xb)]
    diff = sum(d) / n
    if n < 2:
        return Paired(ma, mb, diff, note="needs at least 2 seeds that both sides have", n=n)
    var = sum((x - diff) ** 2 for x in d) / (n - 1)
    return Paired(ma, mb, diff, n=n, **_tested(
        diff, var / n, float(n - 1), level, no_test="the same difference at every seed: zero",
        exact="the same difference at every seed: p = 0"))


__all__ = ["Paired", "Welch", "paired", "welch"]
