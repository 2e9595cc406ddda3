"""A study's comparison table, rebuilt from its committed export in one command.

    python bench/study_table.py docs/data/casrl-v2 [--method casrl] [--base-method pets]
                                [--windows 1-20 21-40] [--alpha 0.05] [--max-eval-violation 0.02]
                                [--max-adapt-violation 0.05] [--pool OTHER_EXPORT[:METHOD,...] ...]

The folder is imported into a throwaway SQLite store (or, given an experiment id and
``--database-url``, read where it is), and everything is computed with the service's
own definitions: per seed, the mean over its feasible episodes of return / oracle return
(``service.results.ceiling``), then seeds as the unit.  It prints, for the finished jobs:

* **primary**: the paired normalized evaluation return, METHOD - BASE, by seed; "beats"
  only at p < ``--alpha``;
* **bounds**: METHOD's mean evaluation and adaptive violation rates against the limits;
* with ``--cells``, each feasible evaluation cell's mean normalized return per method
  (over the seeds where that cell is feasible): where the difference comes from;
* **windows** (reported, no verdict): each method's normalized adaptive return, and for a
  method that records h alone beside h + g (CASRL's ``prior_mse_safe``), g's gain on the safe
  transitions, ``prior_mse_safe - mse_safe`` (> 0: g corrects h), over each window of
  adaptive episodes (1-based, inclusive).

``--pool`` adds the finished seeds of other exports of the same configuration (every
method's run spec equal apart from its seed, which is checked; no seed twice). A study
whose last seeds repeat an earlier experiment's jobs is read that way, and the table says
which experiment each seed came from. ``EXPORT:METHOD,...`` takes only those methods' seeds
from that export: an arm that changes one method of a study (batch 14 changes CASRL alone)
is read against the study's own jobs of the methods it did not rerun.

The last line is JSON.  The casrl-v2 study's rule (``docs/probes.md``) is this table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from service.core.db import Database  # noqa: E402
from service.results.aggregate import cell_means, spread  # noqa: E402
from service.results.cache import MetricCache  # noqa: E402
from service.results.jobs import column_rows, read_columns  # noqa: E402
from service.results.significance import paired  # noqa: E402
from service.results.summary import seed_stats  # noqa: E402
from service.results.summary_table import cell  # noqa: E402
from service.results.experiment_refs import open_or_exit  # noqa: E402
from service.results.windows import adapt_windows, finite_values, windows_or_exit  # noqa: E402

STATS = ("normalized_return", "eval_return", "eval_violation_rate", "violation_rate")


@dataclass
class Study:
    """What the table reads of one experiment (or of several pooled): per method, each statistic by seed."""

    experiment: str
    seeds: dict[str, list[int]]
    stats: dict[str, dict[str, dict[int, float | None]]]
    windows: dict[str, Any]
    cells: dict[str, dict[str, float]] | None
    configs: dict[str, set[str]] = field(default_factory=dict)
    source: dict[str, dict[int, str]] = field(default_factory=dict)  # method -> seed -> experiment

    def only(self, methods: list[str]) -> Study:
        """This study's numbers for ``methods`` alone."""
        keep = lambda d: {m: v for m, v in d.items() if m in methods}  # noqa: E731
        return Study(self.experiment, keep(self.seeds), keep(self.stats), keep(self.windows), None, keep(self.configs),
                     keep(self.source))

    def sources(self) -> dict[str, dict[int, str]]:
        return self.source or {m: {seed: self.experiment for seed in ss} for m, ss in self.seeds.items()}


def run_configs(ref: str, methods: list[str]) -> dict[str, set[str]]:
    """Each method's finished run specs, seed left out, as canonical JSON (an export folder's ``jobs.json``)."""
    path = Path(ref) / "jobs.json"
    if not path.exists():
        return {}
    out: dict[str, set[str]] = {}
    for job in json.loads(path.read_text()):
        if job["method"] in methods and job["status"] == "finished":
            spec = {k: v for k, v in job["run_spec"].items() if k != "seed"}
            out.setdefault(job["method"], set()).add(json.dumps(spec, sort_keys=True))
    return out


def read_study(ref: str, database_url: str | None, scratch: Path, methods: list[str],
               windows: list[tuple[int, int]], with_cells: bool) -> Study:
    scratch.mkdir(parents=True, exist_ok=True)
    db, (exp,) = open_or_exit([ref], database_url, scratch)
    with db.read() as s:
        stats, _, _ = seed_stats(s, MetricCache(), exp, include="finished")
    by = {st.group.method: {name: finite_values(st.by_seed(name)) for name in STATS} for st in stats}
    seeds = {st.group.method: sorted(st.seeds) for st in stats}
    win = adapt_windows(db, exp, methods, windows)
    cells = eval_cells(db, exp, methods) if with_cells and all(m in by for m in methods) else None
    db.engine.dispose()
    return Study(exp, seeds, by, win, cells, run_configs(ref, methods))


def _union(a: dict[Any, Any], b: dict[Any, Any]) -> dict[Any, Any]:
    """Nested dicts merged key by key (``a``'s order first); at the leaves, ``{seed: value}`` maps are joined."""
    out = dict(a)
    for k, v in b.items():
        out[k] = _union(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) else v
    return out


def pooled(a: Study, b: Study, ref_a: str, ref_b: str, methods: list[str]) -> Study:
    """``a`` with ``b``'s seeds added; refused when a method's configuration differs or a seed is in both."""
    for m in methods:
        if a.configs.get(m) and b.configs.get(m) and a.configs[m] != b.configs[m]:
            raise SystemExit(f"--pool {ref_b}: {m}'s run spec differs from {ref_a}'s apart from the seed:\n"
                             f"  {sorted(a.configs[m])}\n  {sorted(b.configs[m])}")
        both = set(a.seeds.get(m, [])) & set(b.seeds.get(m, []))
        if both:
            raise SystemExit(f"--pool {ref_b}: seeds {sorted(both)} of {m} are in both exports")
    seeds = {m: sorted(a.seeds.get(m, []) + b.seeds.get(m, [])) for m in dict.fromkeys([*a.seeds, *b.seeds])}
    source = _union(a.sources(), b.sources())
    configs = {m: a.configs.get(m, set()) | b.configs.get(m, set()) for m in set(a.configs) | set(b.configs)}
    return Study(f"{a.experiment}+{b.experiment}", seeds, _union(a.stats, b.stats), _union(a.windows, b.windows), None,
                 configs, source)


def eval_cells(db: Database, experiment_id: str, methods: list[str]) -> dict[str, dict[str, float]]:
    """Per method, each evaluation cell's mean normalized return over the finished seeds where it is feasible."""
    with db.read() as s:
        jobs, snap = read_columns(s, MetricCache(), experiment_id, [("eval", "normalized_return")])
    out: dict[str, dict[str, float]] = {}
    for method in methods:
        used = [j for j in jobs if j.method == method and j.status == "finished"]
        rows, v = column_rows(snap.columns[("eval", "normalized_return")], snap, used)
        per_seed = cell_means(v.cell, rows, v.value, max(len(snap.cell_ids), 1), len(used))  # (seeds, cells)
        seen = np.isfinite(per_seed).any(0)
        with np.errstate(invalid="ignore"):
            means = np.nanmean(np.where(seen, per_seed, 0.0), 0)
        out[method] = {snap.cell_ids[c]: float(means[c]) for c in np.flatnonzero(seen)}
    return out


def fmt(values: dict[int, float | None], percent: bool = False) -> str:
    """The summary's own cell (``summary_table.cell``): mean [95 % interval] (n seeds)."""
    return cell(spread(values.values()).as_dict(), percent)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("study", help="an export folder (casrl export), or an experiment id with --database-url")
    ap.add_argument("--database-url")
    ap.add_argument("--method", default="casrl")
    ap.add_argument("--base-method", default="pets")
    ap.add_argument("--windows", nargs="+", default=["1-20", "21-40"])
    ap.add_argument("--alpha", type=float, default=0.05)
    ap.add_argument("--max-eval-violation", type=float, default=0.02)
    ap.add_argument("--max-adapt-violation", type=float, default=0.05)
    ap.add_argument("--cells", action="store_true", help="also each feasible evaluation cell's mean normalized return")
    ap.add_argument("--pool", nargs="+", default=[], metavar="EXPORT[:METHOD,...]",
                    help="also the finished seeds of these export folders (same configuration apart from the seed); "
                    "with :METHOD,... only those methods' seeds")
    args = ap.parse_args()
    if args.pool and args.cells:
        raise SystemExit("--cells reads one study: a cell's mean over seeds is not pooled across exports")
    methods = [args.method, args.base_method]
    with tempfile.TemporaryDirectory() as scratch:
        study = read_study(args.study, args.database_url, Path(scratch) / "0", methods, windows_or_exit(args.windows), args.cells)
        for i, ref in enumerate(args.pool, 1):
            other, _, named = ref.partition(":")
            taken = [m for m in methods if m in named.split(",")] if named else methods
            if named and not taken:
                raise SystemExit(f"--pool {ref}: none of {named} is a method this table reads ({', '.join(methods)})")
            extra = read_study(other, None, Path(scratch) / str(i), methods, windows_or_exit(args.windows), False)
            study = pooled(study, extra.only(taken) if named else extra, args.study, other, taken)
    exp, by, windows, cells = study.experiment, study.stats, study.windows, study.cells
    missing = [m for m in methods if m not in by]
    out: dict[str, Any] = {"experiment": exp, "method": args.method, "base_method": args.base_method}
    print(f"experiment {exp}: finished seeds " + ", ".join(f"{m} {ss}" for m, ss in study.seeds.items()))
    if study.source:
        print("seeds by experiment: " + "; ".join(
            f"{m} " + ", ".join(f"{seed} {src}" for seed, src in sorted(by_seed.items())) for m, by_seed in study.source.items()))
        out["source"] = study.source
    if missing:
        print(f"no finished jobs of {', '.join(missing)}: no comparison yet")
        out["missing"] = missing
        print(json.dumps(out, default=str))
        return
    a, b = by[args.method], by[args.base_method]
    print(f"\n| statistic | {args.method} | {args.base_method} | {args.method} - {args.base_method}, paired by seed |")
    print("|---|---|---|---|")
    rows = {}
    for name in STATS:
        va, vb = a[name], b[name]
        test = paired(va, vb).as_dict()
        rows[name] = {args.method: va, args.base_method: vb, "paired": test}
        diff = "-" if test["difference"] is None else (
            f"{test['difference']:+.3f} [{test['ci_low']:.3f}, {test['ci_high']:.3f}], p = {test['p']:.3g} (n={test['n']})"
            if test["p"] is not None else f"{test['difference']:+.3f} (n={test['n']})")
        rate = name.endswith("violation_rate")
        print(f"| {name} | {fmt(va, rate)} | {fmt(vb, rate)} | {diff} |")
    prim = rows["normalized_return"]["paired"]
    beats = bool(prim["difference"] is not None and prim["difference"] > 0 and prim["p"] is not None and prim["p"] < args.alpha)
    ev = [v for v in rows["eval_violation_rate"][args.method].values() if v is not None]
    av = [v for v in rows["violation_rate"][args.method].values() if v is not None]
    bounds = {"eval_violation_mean": float(np.mean(ev)) if ev else None, "adapt_violation_mean": float(np.mean(av)) if av else None}
    bounds["within"] = bool(ev and av and bounds["eval_violation_mean"] <= args.max_eval_violation
                            and bounds["adapt_violation_mean"] <= args.max_adapt_violation)
    print(f"\nprimary: {args.method} beats {args.base_method} (paired normalized eval return > 0 at p < {args.alpha}): {beats}")
    print(f"bounds: eval violations {bounds['eval_violation_mean']} <= {args.max_eval_violation}, adaptive "
          f"{bounds['adapt_violation_mean']} <= {args.max_adapt_violation}: {bounds['within']}")
    print("\n| window (adaptive episodes) | method | normalized adaptive return | g's gain, prior_mse_safe - mse_safe |")
    print("|---|---|---|---|")
    for method, per in windows.items():
        for name, w in per.items():
            gain = finite_values(w["g_gain_safe"])
            print(f"| {name} | {method} | {fmt(finite_values(w['normalized_return']))} | "
                  f"{fmt(gain)} |")
    if cells is not None:
        print(f"\n| cell (l-p_m-c_m index) | {args.method} | {args.base_method} |\n|---|---|---|")
        for cell in sorted(set(cells[args.method]) | set(cells[args.base_method])):
            a_, b_ = cells[args.method].get(cell), cells[args.base_method].get(cell)
            print(f"| {cell} | {'-' if a_ is None else f'{a_:.3f}'} | {'-' if b_ is None else f'{b_:.3f}'} |")
        out["cells"] = cells
    out.update({"rows": rows, "primary_beats": beats, "bounds": bounds, "windows": windows,
                "rule": f"beats at p < {args.alpha}; eval violations <= {args.max_eval_violation}, "
                        f"adaptive <= {args.max_adapt_violation}"})
    print(json.dumps(out, default=str))


if __name__ == "__main__":
    main()
