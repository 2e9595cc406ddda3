"""The per-method summary as a markdown table, next to the claims table.

A results page quotes these numbers.  If someone copies them out of ``summary.json`` by
hand, the page and the store can drift apart.  ``casrl report`` writes this table as
``summary.md``, so the command that rebuilds the figures and the claims table rebuilds
this table too.  Every cell is ``mean [95 % interval] (n)``, from the same
``/summary`` and ``/cost`` payloads the JSON files hold.  Rates are shown in percent.

:func:`cell` is the one rendering of a summary statistic: the terminal's summary table
(``casrl up --submit``, ``casrl submit --wait``, ``casrl status``) prints it too, and the
dashboard's ``summaryCell`` (``service/api/dashboard/app.js``) is the same rule in
JavaScript, so one experiment reads the same number in all three places.  The rule
shows as many decimals as the interval needs not to be rounded away (at least one):
a half-width of 0.064 gets two (``0.53 [0.47, 0.60]``), where a fixed ``.1f`` printed
``0.5 [0.5, 0.6]``.  Rounding is half away from zero on the exact binary value, which
is what JavaScript's ``toFixed`` does, so the two renderings agree digit for digit.
"""

from __future__ import annotations

import math
from decimal import ROUND_HALF_UP, Decimal
from typing import Any

from sqlalchemy.orm import Session

from service.results.cache import MetricCache
from service.results.cost import cost
from service.results.jobs import DEFAULT_WINDOW
from service.results.summary import summary

#: (summary statistic, column header, shown as a percentage)
COLUMNS: tuple[tuple[str, str, bool], ...] = (
    ("final_return", "adaptive return, last {w}", False),
    ("violation_rate", "adaptive violations", True),
    ("early_violation_rate", "early violations, first {w}", True),
    ("eval_return", "eval return", False),
    ("eval_violation_rate", "eval violations", True),
)

#: the statistics read against the oracle's ceiling: a second table, only for an experiment with oracle jobs
CEILING_COLUMNS: tuple[tuple[str, str, bool], ...] = (
    ("normalized_return", "eval return / oracle", False),
    ("normalized_final_return", "adaptive return / oracle, last {w}", False),
    ("feasible_eval_return", "eval return, feasible cells", False),
)


#: the most decimals a cell shows (a narrower interval is shown as this many)
MAX_DECIMALS = 6
#: what the cells are: the caption of every rendering of the summary (terminal, summary.md, dashboard)
CELL_KIND = "mean [95 % Student-t interval] (n seeds) of per-seed values"


def decimals(mean: float, half: float | None) -> int:
    """Decimals for a cell: enough that the interval's half-width shows a non-zero digit (at least 1).

    Without an interval (n = 1, or every seed equal) the mean gets 3 significant digits
    (at least 1 decimal).  The loop multiplies by exact powers of ten, the same floating-point
    operations as the dashboard's copy of this rule, so both pick the same count.
    """
    d = 1
    if half is not None and math.isfinite(half) and half > 0:
        while half * 10**d < 1 and d < MAX_DECIMALS:
            d += 1
    elif math.isfinite(mean) and mean != 0:
        while abs(mean) * 10**d < 100 and d < MAX_DECIMALS:
            d += 1
    return d


def fixed(x: float, d: int) -> str:
    """``x`` with ``d`` decimals, rounded half away from zero on its exact value (JavaScript's ``toFixed``)."""
    q = Decimal(x + 0.0).quantize(Decimal(1).scaleb(-d), rounding=ROUND_HALF_UP)  # + 0.0: no "-0.0" for a -0.0
    return format(q, "f")


def cell(stat: dict[str, Any], percent: bool = False) -> str:
    """``mean [low, high] (n=k)``; the interval is left out where it is null (n = 1), and n = 0 is a dash.

    Rates (``percent``) are shown in percent, each number followed by ``" %"``.
    """
    n, mean = stat.get("n") or 0, stat.get("mean")
    if n == 0 or mean is None:
        return "–"
    scale = 100 if percent else 1
    unit = " %" if percent else ""
    m = scale * mean
    lo, hi = stat.get("ci_low"), stat.get("ci_high")
    if lo is None or hi is None:
        return f"{fixed(m, decimals(m, None))}{unit} (n={n})"
    lo, hi = scale * lo, scale * hi
    d = decimals(m, (hi - lo) / 2)
    return f"{fixed(m, d)}{unit} [{fixed(lo, d)}{unit}, {fixed(hi, d)}{unit}] (n={n})"


def column_headers(window: float) -> list[str]:
    """The statistics' column headers, with the window in them (``adaptive return, last 10 %``)."""
    w = f"{100 * window:g} %"
    return [h.format(w=w) for _, h, _ in COLUMNS]


def method_cells(method: dict[str, Any]) -> list[str]:
    """One method's row of :data:`COLUMNS` cells, from its entry in ``/summary``'s ``methods``."""
    return [cell(method[name], percent) for name, _, percent in COLUMNS]


def to_markdown(summary: dict[str, Any], cost: dict[str, Any]) -> str:
    """One row per (env, method): jobs (finished), each summary statistic, core-hours per job."""
    window = f"{100 * summary['window']:g} %"
    per_job = {(m["env"], m["method"]): m.get("core_hours_per_job") for m in cost["methods"]}
    headers = ["env", "method", "jobs (finished)", *column_headers(summary["window"]), "core-hours per job"]
    lines = [
        f"# Summary: experiment {summary['experiment_id']}",
        "",
        f"Per method: {CELL_KIND}. "
        f"Return is over the last {window} of the planned adaptive episodes, early violations over the first {window}, "
        "violations are fractions of steps, and evaluation is over the grid's cells. "
        f"Core-hours per job: {cost['definition']}.",
        "",
        "| " + " | ".join(headers) + " |",
        "|" + "---|" * len(headers),
    ]
    for m in summary["methods"]:
        hours = per_job.get((m["env"], m["method"]))
        row = [m["env"], m["method"], f"{m['seeds']} ({m['status'].get('finished', 0)})"]
        row += method_cells(m)
        row.append("–" if hours is None else f"{hours:.2f}")
        lines.append("| " + " | ".join(row) + " |")
    if summary.get("feasible_min") is not None:
        lines += ceiling_table(summary, window)
    return "\n".join(lines) + "\n"


def ceiling_table(summary: dict[str, Any], window: str) -> list[str]:
    """The returns read against the ceiling, with the evaluation episodes each seed's ratio left out."""
    headers = ["env", "method", *(h.format(w=window) for _, h, _ in CEILING_COLUMNS),
               "eval episodes: feasible / infeasible / no oracle"]
    lines = [
        "",
        "## Read against the ceiling",
        "",
        f"Per method: {CELL_KIND}, over each seed's feasible episodes only: those whose oracle return (the planner on "
        f"the true dynamics, same seed and episode) is at least {summary['feasible_min']:g}. The episodes left out "
        "are counted in the last column, summed over seeds.",
        "",
        "| " + " | ".join(headers) + " |",
        "|" + "---|" * len(headers),
    ]
    for m in summary["methods"]:
        c = (m.get("ceiling") or {}).get("eval", {})
        counts = f"{c.get('feasible', 0)} / {c.get('infeasible', 0)} / {c.get('unpaired', 0)}"
        lines.append("| " + " | ".join([m["env"], m["method"], *(cell(m[k], p) for k, _, p in CEILING_COLUMNS), counts]) + " |")
    return lines


def summary_markdown(
    session: Session, cache: MetricCache, experiment_id: str, env: str | None = None,
    window: float = DEFAULT_WINDOW, include: str = "all",
) -> str:
    """``/summary`` and ``/cost`` over the same jobs, read in one session, as :func:`to_markdown`'s table."""
    stats = summary(session, cache, experiment_id, env=env, window=window, include=include)
    return to_markdown(stats, cost(session, cache, experiment_id, env=env, include=include))


__all__ = ["CELL_KIND", "COLUMNS", "cell", "column_headers", "decimals", "fixed", "method_cells", "summary_markdown", "to_markdown"]
