"""The per-method summary as a markdown table, next to the claims table.

A results page quotes these numbers.  If someone copies them out of ``summary.json`` by
hand, the page and the store can drift apart.  ``casrl report`` writes this table as
``summary.md``, so the command that rebuilds the figures and the claims table rebuilds
this table too.  Every cell is ``mean [95 % interval] (n)``, from the same
``/summary`` and ``/cost`` payloads the JSON files hold.  Rates are shown in percent.
"""

from __future__ import annotations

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


def _value(x: float, percent: bool) -> str:
    return f"{100 * x:.1f} %" if percent else f"{x:.1f}"


def cell(stat: dict[str, Any], percent: bool = False) -> str:
    """``mean [low, high] (n=k)``; the interval is left out at n = 1, and n = 0 is a dash."""
    n, mean = stat.get("n") or 0, stat.get("mean")
    if n == 0 or mean is None:
        return "–"
    if stat.get("ci_low") is None or stat.get("ci_high") is None:
        return f"{_value(mean, percent)} (n={n})"
    return f"{_value(mean, percent)} [{_value(stat['ci_low'], percent)}, {_value(stat['ci_high'], percent)}] (n={n})"


def to_markdown(summary: dict[str, Any], cost: dict[str, Any]) -> str:
    """One row per (env, method): jobs (finished), each summary statistic, core-hours per job."""
    window = f"{100 * summary['window']:g} %"
    per_job = {(m["env"], m["method"]): m.get("core_hours_per_job") for m in cost["methods"]}
    headers = ["env", "method", "jobs (finished)", *(h.format(w=window) for _, h, _ in COLUMNS), "core-hours per job"]
    lines = [
        f"# Summary: experiment {summary['experiment_id']}",
        "",
        f"Per method: mean [95 % Student-t interval] (n seeds) of per-seed values. "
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
        row += [cell(m[name], percent) for name, _, percent in COLUMNS]
        row.append("–" if hours is None else f"{hours:.2f}")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def summary_markdown(
    session: Session, cache: MetricCache, experiment_id: str, env: str | None = None,
    window: float = DEFAULT_WINDOW, include: str = "all",
) -> str:
    """``/summary`` and ``/cost`` over the same jobs, read in one session, as :func:`to_markdown`'s table."""
    stats = summary(session, cache, experiment_id, env=env, window=window, include=include)
    return to_markdown(stats, cost(session, cache, experiment_id, env=env, include=include))


__all__ = ["COLUMNS", "cell", "summary_markdown", "to_markdown"]
