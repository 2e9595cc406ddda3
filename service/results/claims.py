"""The paper's claims as measurable checks, judged by t-tests on per-seed values.

A claim is a list of checks.  A check compares one per-seed statistic of two sides
(a method, optionally restricted to a region of the evaluation grid, or the per-seed
difference of two methods: ``Side.minus``) and says which way the paper expects the
difference ``a - b`` to go.  C4's two ``minus`` checks ("especially for CASRL") were
written in session 9, after casrl and casrl-no-pretrain had run but before
maml-no-pretrain had; they put a sentence of the paper into numbers.

**Which test.**  The verdict comes from **Welch's** two-sample t-test on the per-seed
values, the test the study fixed before its data.  A run's episodes are decided by its
seed alone, though, so two sides that ran the same episode schedule meet the same
disturbances at the same seed, and much of the spread across seeds is how hard each
seed's draws are.  For those checks (every check of the paper's specs: all methods but
PCPO share one schedule) the **paired t-test** on the per-seed differences is reported
beside it (``paired``, with its own ``paired_verdict`` by the same rules): the sharper
reading of the same seeds, never a replacement chosen after seeing the p.

Each check gets a verdict from its 95 % interval (equivalently, the test's p against
``alpha``):

* ``less`` / ``greater``: *supports* when the interval excludes 0 on the expected side,
  *contradicts* when it excludes 0 on the other side, else *inconclusive*;
* ``similar`` (the paper's "unchanged"): *supports* when the interval lies inside
  ``± margin · |mean(b)|``, *contradicts* when it lies wholly outside, else inconclusive;
* ``not_much_less`` (the paper's "at small cost"): *supports* when the interval's lower
  end is above ``-margin · |mean(b)|``, *contradicts* when its upper end is below it;
* ``report``: shown for context, no verdict. A check's ``context`` says why it is there; the
  post-hoc checks (``POST_HOC``) are statistics chosen after a study's data were seen, so
  they are hypotheses for the next study and never enter a verdict.

A claim is **reproduced** when every check supports it, **not reproduced** when any
check contradicts it, **partly not run** when a method it needs is not in the
experiment (and nothing contradicts it), and otherwise **inconclusive at this n**.
The definitions are data (:data:`PAPER_CLAIMS`), so the table states exactly what was
tested; margins are stated in the table too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from sqlalchemy.orm import Session

from service.core.types import finite_or_none
from service.results.aggregate import cell_means
from service.results.cache import MetricCache
from service.results.grid import Grid, grid_for
from service.results.jobs import DEFAULT_WINDOW, ResultError, column_rows, job_groups, read_columns, used_jobs
from service.results.significance import paired, welch
from service.results.summary import METRIC_PHASE, SeedStats, seed_stats

Expect = Literal["less", "greater", "similar", "not_much_less", "report"]
ALPHA = 0.05


@dataclass(frozen=True)
class Side:
    """A method's per-seed values, over a region of the eval grid when ``region`` is set.

    Regions: ``corners`` (every varied parameter at an end of its range), ``centre``
    (every varied parameter at its middle grid value(s)), ``high:NAME`` / ``low:NAME``
    (parameter NAME at its highest / lowest grid value).

    With ``minus``, a seed's value is the method's minus that method's at the same seed
    (seeds where both have one): what an ablation costs, so that "matters most for CASRL"
    compares CASRL's cost with a baseline's seed by seed.
    """

    method: str
    region: str | None = None
    minus: str | None = None

    @property
    def methods(self) -> tuple[str, ...]:
        return (self.method,) if self.minus is None else (self.method, self.minus)

    @property
    def label(self) -> str:
        base = self.method if self.minus is None else f"({self.method} − {self.minus})"
        return base + (f" @ {self.region}" if self.region else "")


@dataclass(frozen=True)
class Check:
    metric: str  # a statistic of seed_stats; with a region: an eval metric (e.g. violation_rate)
    a: Side
    b: Side
    expect: Expect
    margin: float = 0.0  # for similar / not_much_less, relative to |mean(b)|
    envs: tuple[str, ...] | None = None  # only on these environments
    context: str = ""  # why a report check is there, shown with it (e.g. POST_HOC)

    def applies(self, env: str) -> bool:
        return self.envs is None or env in self.envs


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    checks: tuple[Check, ...] = field(default_factory=tuple)


#: the note of a report-only check whose statistic was chosen after the data were seen
POST_HOC = "post hoc: chosen after the cart-pole study's data; a hypothesis, not a verdict"

_C, _NP, _NPT, _NPS = Side("casrl"), Side("casrl-no-prior"), Side("casrl-no-pretrain"), Side("casrl-no-prioritized")

#: The paper's claims (Sections VI-B to VI-D) in measurable form.
PAPER_CLAIMS: tuple[Claim, ...] = (
    Claim(
        "C1",
        "During adaptive training CASRL violates less than PETS and MAML, and returns more than MAML.",
        (
            Check("violation_rate", _C, Side("pets"), "less"),
            Check("violation_rate", _C, Side("maml"), "less"),
            Check("final_return", _C, Side("maml"), "greater"),
            Check("violating_episode_fraction", _C, Side("pets"), "report", context=POST_HOC),
            Check("violating_episode_fraction", _C, Side("maml"), "report", context=POST_HOC),
        ),
    ),
    Claim(
        "C2",
        "The prior safety constraint cuts violations, most in early training, at small cost in return.",
        (
            Check("early_violation_rate", _C, _NP, "less"),
            # the cut is largest early: (early - overall) violation rate is lower with the prior
            Check("early_excess_violation_rate", _C, _NP, "less"),
            Check("final_return", _C, _NP, "not_much_less", margin=0.1),
            Check("violating_episode_fraction", _C, _NP, "report", context=POST_HOC),
        ),
    ),
    Claim(
        "C3",
        "After adaptation, cart-pole violations gather at the grid corners; feeding violations at high forward head speed.",
        (
            Check("violation_rate", Side("casrl", "corners"), Side("casrl", "centre"), "greater", envs=("cartpole",)),
            Check("violation_rate", Side("casrl", "high:a_f"), Side("casrl", "low:a_f"), "greater", envs=("feeding",)),
        ),
    ),
    Claim(
        "C4",
        "Pre-training matters, most for CASRL (casrl vs casrl-no-pretrain, with MAML as the baseline).",
        (
            Check("final_return", _C, _NPT, "greater"),
            Check("violation_rate", _C, _NPT, "less"),
            # "especially for CASRL": pre-training's gain, seed by seed, against MAML's
            Check("final_return", Side("casrl", minus="casrl-no-pretrain"), Side("maml", minus="maml-no-pretrain"), "greater"),
            Check("violation_rate", Side("casrl", minus="casrl-no-pretrain"), Side("maml", minus="maml-no-pretrain"), "less"),
            Check("final_return", _NPT, Side("maml"), "report"),
        ),
    ),
    Claim(
        "C5",
        "Prioritized sampling lowers the unsafe-region one-step MSE and leaves the safe-region MSE unchanged.",
        (
            Check("mse_unsafe", _C, _NPS, "less"),
            Check("mse_safe", _C, _NPS, "similar", margin=0.25),
        ),
    ),
)


TEST_TEXT = (
    "Welch's two-sample t-test on per-seed values; 95% Welch interval of mean(a) - mean(b). "
    "Beside it, where both sides ran the same episode schedule (a seed draws the same disturbances for every method): "
    "the paired t-test on the per-seed differences over the seeds every method of the check finished, with its own verdict"
)


# ----------------------------------------------------------------------------- verdicts
def check_verdict(expect: Expect, test: dict[str, Any], margin: float) -> str:
    """supports / contradicts / inconclusive (or "" for a report-only check)."""
    if expect == "report":
        return ""
    low, high, diff, p = test["ci_low"], test["ci_high"], test["difference"], test["p"]
    if low is None or high is None or diff is None:
        return "inconclusive"
    if expect in ("less", "greater"):
        if p is None or p >= ALPHA or diff == 0:
            return "inconclusive"
        return "supports" if (diff < 0) == (expect == "less") else "contradicts"
    m = margin * abs(test["mean_b"] or 0.0)
    if expect == "similar":
        if -m <= low and high <= m:
            return "supports"
        return "contradicts" if low > m or high < -m else "inconclusive"
    if expect == "not_much_less":
        if low >= -m:
            return "supports"
        return "contradicts" if high < -m else "inconclusive"
    raise ValueError(f"unknown expectation {expect!r}")


def claim_verdict(verdicts: list[str]) -> str:
    """reproduced / not reproduced / inconclusive at this n; "not run" (partly) when methods are missing."""
    checks = [v for v in verdicts if v != ""]
    judged = [v for v in checks if v != "not run"]
    if not judged:
        return "not run"
    if "contradicts" in judged:
        return "not reproduced"
    if len(judged) < len(checks):
        return f"partly not run ({len(checks) - len(judged)} of {len(checks)} checks)"
    if all(v == "supports" for v in judged):
        return "reproduced"
    return "inconclusive at this n"


# ----------------------------------------------------------------------------- regions of the grid
def _in_region(region: str, grid: Grid, index: tuple[int, ...]) -> bool:
    sizes = {n: len(grid.values[n]) for n in grid.names}
    varied = [k for k, n in enumerate(grid.names) if sizes[n] > 1]
    kind, _, name = region.partition(":")
    if kind in ("high", "low"):
        if name not in grid.names:
            raise ResultError(f"region {region!r}: {grid.env} has no parameter {name!r}")
        k = grid.names.index(name)
        return index[k] == (sizes[name] - 1 if kind == "high" else 0)
    if kind == "corners":
        return bool(varied) and all(index[k] in (0, sizes[grid.names[k]] - 1) for k in varied)
    if kind == "centre":
        def middle(n: int) -> set[int]:
            return {n // 2} if n % 2 else {n // 2 - 1, n // 2}

        return bool(varied) and all(
            index[k] in middle(sizes[grid.names[k]]) and 0 < index[k] < sizes[grid.names[k]] - 1 for k in varied
        )
    raise ResultError(f"unknown region {region!r}")


def region_values(
    session: Session, cache: MetricCache, experiment_id: str, env: str, method: str, metric: str, region: str, include: str
) -> dict[int, float | None]:
    """Per seed: the mean over the region's cells of the seed's mean eval ``metric`` in each cell."""
    jobs, snap = read_columns(session, cache, experiment_id, [("eval", metric)])
    group = next((g for g in job_groups(jobs, env, None, include) if g.method == method), None)
    if group is None:
        return {}
    grid = grid_for(group.jobs[0])
    codes = {cell_id: code for code, cell_id in enumerate(snap.cell_ids)}
    chosen = sorted(c for cell_id, c in codes.items() if cell_id in grid.cells and _in_region(region, grid, grid.cells[cell_id]))
    used = used_jobs(group, include)
    rows, v = column_rows(snap.columns[("eval", metric)], snap, used)
    slot = np.full(max(len(snap.cell_ids), 1), -1, dtype=np.int64)
    slot[chosen] = np.arange(len(chosen))
    pos = slot[v.cell] if len(v.cell) else np.empty(0, dtype=np.int64)
    keep = pos >= 0
    per_cell = cell_means(pos[keep], rows[keep], v.value[keep], max(len(chosen), 1), len(used))
    ok = np.isfinite(per_cell)
    count = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_seed = np.where(count > 0, np.where(ok, per_cell, 0.0).sum(axis=1) / np.maximum(count, 1), np.nan)
    return {j.seed: finite_or_none(x) for j, x in zip(used, per_seed)}


# ----------------------------------------------------------------------------- evaluation
def evaluate(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    claims: tuple[Claim, ...] = PAPER_CLAIMS,
    window: float = DEFAULT_WINDOW,
    include: str = "all",
) -> dict[str, Any]:
    """Every claim on every environment of the experiment: per check the test and its verdict."""
    stats, snap, jobs = seed_stats(session, cache, experiment_id, None, window, include, extra=True)
    by_key = {(s.group.env, s.group.method): s for s in stats}
    envs = sorted({j.env for j in jobs})
    out = []
    for env in envs:
        for claim in claims:
            rows = []
            for check in claim.checks:
                if not check.applies(env):
                    continue
                rows.append(_run_check(session, cache, experiment_id, env, check, by_key, include))
            if rows:
                out.append(
                    {
                        "env": env,
                        "claim": claim.id,
                        "text": claim.text,
                        # a report-only check never enters the verdict, not even as "not run"
                        "verdict": claim_verdict([r["verdict"] for r in rows if r["expect"] != "report"]),
                        "checks": rows,
                    }
                )
    return {
        "experiment_id": experiment_id,
        "window": window,
        "include": include,
        "alpha": ALPHA,
        "test": TEST_TEXT,
        "seq": snap.seq,
        "claims": out,
    }


def _run_check(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    env: str,
    check: Check,
    by_key: dict[tuple[str, str], SeedStats],
    include: str,
) -> dict[str, Any]:
    head = {
        "metric": check.metric,
        "a": check.a.label,
        "b": check.b.label,
        "expect": check.expect,
        "margin": check.margin,
        **({"context": check.context} if check.context else {}),  # not "note": Welch's and "not run" use that key
    }
    methods = [*check.a.methods, *check.b.methods]
    missing = [m for m in methods if (env, m) not in by_key]
    if missing:
        return {**head, "verdict": "not run", "note": f"no jobs of {', '.join(sorted(set(missing)))} on {env}"}

    def method_values(method: str, region: str | None) -> dict[int, float | None]:
        if region is None:
            return by_key[(env, method)].by_seed(check.metric)
        return region_values(session, cache, experiment_id, env, method, check.metric, region, include)

    def values(side: Side) -> dict[int, float | None]:
        v = method_values(side.method, side.region)
        if side.minus is None:
            return v
        w = method_values(side.minus, side.region)
        return {s: x - w[s] for s, x in v.items() if x is not None and w.get(s) is not None}

    try:
        va, vb = values(check.a), values(check.b)
    except ResultError as exc:  # e.g. a sampled evaluation has no grid regions
        return {**head, "verdict": "not run", "note": str(exc)}
    test = welch(list(va.values()), list(vb.values())).as_dict()
    phase = "eval" if check.a.region or check.b.region else METRIC_PHASE[check.metric]
    seeds = _paired_seeds([by_key[(env, m)] for m in methods], phase)
    by_seed = paired({s: va.get(s) for s in seeds}, {s: vb.get(s) for s in seeds}).as_dict() if seeds is not None else None
    return {**head, **test, "verdict": check_verdict(check.expect, test, check.margin), "paired": by_seed,
            "paired_verdict": check_verdict(check.expect, by_seed, check.margin) if by_seed is not None else None}


def _paired_seeds(sides: list[SeedStats], phase: str) -> set[int] | None:
    """The seeds every one of ``sides`` finished on one schedule (None where schedules differ)."""
    seeds: set[int] | None = None
    for other in sides[1:]:
        pair = sides[0].paired_seeds(other, phase)
        if pair is None:
            return None
        seeds = pair if seeds is None else seeds & pair
    return seeds


# ----------------------------------------------------------------------------- markdown
_EXPECT_TEXT = {
    "less": "a < b",
    "greater": "a > b",
    "similar": "|a − b| ≤ {m:g}·|b|",
    "not_much_less": "a ≥ b − {m:g}·|b|",
    "report": "(context)",
}


def _num(x: float | None) -> str:
    return "–" if x is None else f"{x:.3g}"


def _p(x: float | None) -> str:
    if x is None:
        return "–"
    return "< 0.001" if x < 1e-3 else f"{x:.3f}"


def to_markdown(result: dict[str, Any]) -> str:
    """The claims table: numbers, n, 95 % interval, p and a verdict per check and per claim."""
    lines = [
        f"# Claims: experiment {result['experiment_id']}",
        "",
        f"Test: {result['test']}. A check supports its claim when its interval excludes 0 on the expected side "
        f"(p < {result['alpha']}), or for a margin check lies on the right side of the margin. "
        f"Early/final windows: {result['window']:g} of the adaptive episodes; jobs: {result['include']}.",
        "",
        "| env | claim | verdict | statistic | a | b | expected | n (a, b) | mean a | mean b | a − b [95 % CI] | p | check "
        "| paired: n, a − b [95 % CI] | paired p | paired check |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in result["claims"]:
        for i, r in enumerate(c["checks"]):
            head = [c["env"], c["claim"], f"**{c['verdict']}**"] if i == 0 else ["", "", ""]
            expected = _EXPECT_TEXT[r["expect"]].format(m=r["margin"])
            if r["expect"] == "report" and r.get("context"):
                expected = f"(context; {r['context']})"
            if r["verdict"] == "not run":
                numbers = ["–", "–", "–", "–", "–", f"not run: {r.get('note', '')}", "–", "–", "–"]
            else:
                ci = f"{_num(r['difference'])} [{_num(r['ci_low'])}, {_num(r['ci_high'])}]"
                numbers = [f"{r['n_a']}, {r['n_b']}", _num(r["mean_a"]), _num(r["mean_b"]), ci, _p(r["p"]), r["verdict"] or "–"]
                pr = r.get("paired")
                if pr is None:
                    numbers += ["– (other schedules)", "–", "–"]
                else:
                    numbers += [f"{pr['n']}, {_num(pr['difference'])} [{_num(pr['ci_low'])}, {_num(pr['ci_high'])}]",
                                _p(pr["p"]), r["paired_verdict"] or "–"]
            row = [*head, r["metric"], r["a"], r["b"], expected, *numbers]
            lines.append("| " + " | ".join(str(x).replace("|", "\\|") for x in row) + " |")  # a cell's | would end it
    lines += ["", "Claims:", ""]
    lines += [f"- **{c['claim']}** on {c['env']}: {c['verdict']}. {c['text']}" for c in result["claims"]]
    return "\n".join(lines) + "\n"


__all__ = ["ALPHA", "PAPER_CLAIMS", "POST_HOC", "Check", "Claim", "Side", "check_verdict", "claim_verdict", "evaluate", "region_values", "to_markdown"]
