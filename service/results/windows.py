"""Windows of adaptive episodes: each finished seed's normalized adaptive return and g's gain over them.

A study's verdict is read on the evaluation, but how a method learns shows in its adaptive
episodes, which are paired by seed too (the same draws meet every method of a seed). The study
table prints these per method; the probe comparison tests them variant against base. One
definition serves both, so a window means the same number in each.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.core.db import Database
from service.core.types import finite_or_none
from service.results.aggregate import row_means
from service.results.cache import MetricCache
from service.results.jobs import episode_matrix, read_columns

ADAPT_KEYS = [("adapt", "normalized_return"), ("adapt", "mse_safe"), ("adapt", "prior_mse_safe")]


def parse_windows(specs: list[str]) -> list[tuple[int, int]]:
    """``["1-20", "21-40"]`` -> ``[(0, 20), (20, 40)]``: 1-based inclusive -> 0-based half-open."""
    out = []
    for w in specs:
        a, _, b = w.partition("-")
        bad = ValueError(f"window {w!r}: want FIRST-LAST with 1 <= FIRST <= LAST")
        try:
            lo, hi = int(a), int(b or a)
        except ValueError:
            raise bad from None
        if not 1 <= lo <= hi:
            raise bad
        out.append((lo - 1, hi))
    return out


def windows_or_exit(specs: list[str]) -> list[tuple[int, int]]:
    """:func:`parse_windows` for a command line: a bad window ends the command with its message."""
    try:
        return parse_windows(specs)
    except ValueError as e:
        raise SystemExit(str(e)) from None


def window_name(window: tuple[int, int]) -> str:
    lo, hi = window
    return f"{lo + 1}-{hi}"


def finite_values(d: dict[int, Any]) -> dict[int, float | None]:
    """Each value as a float, None where it is missing or not finite (JSON has no NaN)."""
    return {k: finite_or_none(v) for k, v in d.items()}


def adapt_windows(db: Database, experiment_id: str, methods: list[str], windows: list[tuple[int, int]]) -> dict[str, Any]:
    """Per method and window, each finished seed's normalized adaptive return and g's gain
    (``prior_mse_safe - mse_safe``: > 0 where g corrects h), None where the seed has no value there."""
    with db.read() as s:
        jobs, snap = read_columns(s, MetricCache(), experiment_id, ADAPT_KEYS)
    out: dict[str, Any] = {}
    for method in methods:
        used = [j for j in jobs if j.method == method and j.status == "finished"]
        if not used:
            continue
        width = max(hi for _, hi in windows)
        norm, learned, prior = (episode_matrix(snap.columns[k], snap, used, width) for k in ADAPT_KEYS)
        width = max(m.shape[1] for m in (norm, learned, prior))
        norm, learned, prior = (np.pad(m, ((0, 0), (0, width - m.shape[1])), constant_values=np.nan)
                                for m in (norm, learned, prior))
        gain = prior - learned
        per = {}
        for lo, hi in windows:
            per[window_name((lo, hi))] = {
                "normalized_return": finite_values(dict(zip((j.seed for j in used), row_means(norm, lo, hi).tolist()))),
                "g_gain_safe": finite_values(dict(zip((j.seed for j in used), row_means(gain, lo, hi).tolist()))),
            }
        out[method] = per
    return out
