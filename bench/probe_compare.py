"""Two probe experiments (one variant each) compared by seed, with the service's own statistics.

    python bench/probe_compare.py BASE VARIANT [--method casrl] [--base-method pets] [--database-url URL]
                                  [--alpha 0.1] [--max-violation 0.02] [--windows 51-100 ...]

``BASE`` and ``VARIANT`` are export folders (``casrl export``; they are imported into one
throwaway store, so a committed batch is compared by one command) or experiment ids in one
store (``DATABASE_URL``, or the local ``casrl-data`` one).  Either may be several joined by commas, batches at disjoint seeds
read as one pool (each normalised by its own oracle jobs); a seed in two of them is refused,
since the pairing is by seed.  For ``--method`` in each, the per-seed statistics come from
``service.results.summary.seed_stats`` (the definitions ``/summary`` serves: normalized
returns over the feasible episodes of each seed, read against that experiment's own
oracle jobs), and each is compared by the paired t-test over the seeds both finished.
``--base-method`` reads another method in BASE (CASRL against PETS at the same seeds, say).
The last line is JSON, with the decision rule of docs/probes.md applied: adopt when the
paired normalized evaluation return is higher at p < alpha over >= min-seeds seeds (3, the
probes' rule; a study's rule may ask for all five) and the variant's mean evaluation violation
rate is <= max-violation (and, when given, its mean adaptive violation rate <= max-adapt-violation).
Fewer seeds than that decide nothing, whatever the p-value: the decision is then false.
``--windows`` adds the same paired test on the normalized adaptive return over each window of
adaptive episodes (``service.results.windows``, the study table's definition): reported beside the
decision, never part of it.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

from service.core.db import Database
from service.results.cache import MetricCache
from service.results.experiment_refs import open_or_exit
from service.results.significance import paired
from service.results.summary import seed_stats
from service.results.windows import adapt_windows, window_name, windows_or_exit

STATS = ("normalized_return", "normalized_final_return", "eval_return", "final_return", "eval_violation_rate",
         "violation_rate")


def per_seed(db: Database, experiment_ids: str, method: str) -> dict[str, dict[int, float | None]]:
    """Each statistic by seed for ``method``, over one experiment or a comma-joined pool of them."""
    pooled: dict[str, dict[int, float | None]] = {name: {} for name in STATS}
    for experiment_id in experiment_ids.split(","):
        with db.read() as s:
            stats, _, _ = seed_stats(s, MetricCache(), experiment_id, include="finished")
        st = next((x for x in stats if x.group.method == method), None)
        if st is None:
            raise SystemExit(f"{experiment_id}: no finished {method} jobs")
        for name in STATS:
            values = st.by_seed(name)
            if twice := sorted(set(values) & set(pooled[name])):
                raise SystemExit(f"{experiment_id}: seeds {twice} are already in the pool; pool batches at disjoint seeds")
            pooled[name].update(values)
    return pooled


def per_seed_windows(db: Database, experiment_ids: str, method: str,
                     windows: list[tuple[int, int]]) -> dict[str, dict[int, float | None]]:
    """Each window's normalized adaptive return by seed for ``method``, over one experiment or a pool
    (:func:`per_seed` has already refused a seed in two of them)."""
    pooled: dict[str, dict[int, float | None]] = {}
    for experiment_id in experiment_ids.split(","):
        for name, values in adapt_windows(db, experiment_id, [method], windows).get(method, {}).items():
            pooled.setdefault(name, {}).update(values["normalized_return"])
    return pooled


def _mean(values: dict[int, float | None]) -> float | None:
    present = [v for v in values.values() if v is not None]
    return sum(present) / len(present) if present else None


def decide(out: dict[str, Any], variant: dict[str, dict[int, float | None]], alpha: float, min_seeds: int,
           max_violation: float, max_adapt_violation: float | None) -> dict[str, Any]:
    """The rule applied to the paired test in ``out``, with each of its conditions, so a reader sees which one failed."""
    n = out["normalized_return"]
    eval_vio, adapt_vio = _mean(variant["eval_violation_rate"]), _mean(variant["violation_rate"])
    checks = {
        f"paired seeds >= {min_seeds}": n["n"] >= min_seeds,
        f"higher at p < {alpha}": n["difference"] is not None and n["difference"] > 0 and n["p"] is not None and n["p"] < alpha,
        f"mean eval violation rate <= {max_violation}": eval_vio is not None and eval_vio <= max_violation,
    }
    if max_adapt_violation is not None:
        checks[f"mean adaptive violation rate <= {max_adapt_violation}"] = (
            adapt_vio is not None and adapt_vio <= max_adapt_violation)
    return {"rule": "paired normalized eval return: " + "; ".join(checks), "checks": checks,
            "variant_eval_violation_rate": eval_vio, "variant_adapt_violation_rate": adapt_vio,
            "adopt_as_candidate": all(checks.values())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("base")
    ap.add_argument("variant")
    ap.add_argument("--method", default="casrl")
    ap.add_argument("--base-method", help="the method read in BASE (default: --method)")
    ap.add_argument("--database-url")
    ap.add_argument("--alpha", type=float, default=0.1)
    ap.add_argument("--max-violation", type=float, default=0.02, help="the variant's mean evaluation violation rate")
    ap.add_argument("--max-adapt-violation", type=float, help="the variant's mean adaptive violation rate (unchecked if unset)")
    ap.add_argument("--min-seeds", type=int, default=3, help="paired seeds the decision needs")
    ap.add_argument("--windows", nargs="+", default=[], metavar="FIRST-LAST",
                    help="windows of adaptive episodes (1-based, inclusive) to compare as well, outside the decision")
    args = ap.parse_args()
    windows = windows_or_exit(args.windows)
    base_method = args.base_method or args.method
    base_refs, variant_refs = args.base.split(","), args.variant.split(",")
    with tempfile.TemporaryDirectory() as scratch:
        db, ids = open_or_exit(base_refs + variant_refs, args.database_url, Path(scratch))
        base_ids, variant_ids = ",".join(ids[:len(base_refs)]), ",".join(ids[len(base_refs):])
        a, b = per_seed(db, variant_ids, args.method), per_seed(db, base_ids, base_method)
        wa, wb = ((per_seed_windows(db, ids_, m, windows) if windows else {})
                  for ids_, m in ((variant_ids, args.method), (base_ids, base_method)))
        db.engine.dispose()
    out: dict[str, Any] = {"base": args.base, "variant": args.variant, "method": args.method, "base_method": base_method}
    for name in STATS:
        test = paired(a[name], b[name]).as_dict()
        out[name] = {"variant_by_seed": a[name], "base_by_seed": b[name], **test}
        print(f"{name:24s} n={test['n']} variant-base={test['difference']} [{test['ci_low']}, {test['ci_high']}] p={test['p']}")
    if windows:
        out["windows"] = {}
        for name in map(window_name, windows):  # in the order given
            test = paired(wa.get(name, {}), wb.get(name, {})).as_dict()
            out["windows"][name] = {"variant_by_seed": wa.get(name, {}), "base_by_seed": wb.get(name, {}), **test}
            print(f"adaptive {name:15s} n={test['n']} variant-base={test['difference']} [{test['ci_low']}, {test['ci_high']}] p={test['p']}")
    out["decision"] = decide(out, a, args.alpha, args.min_seeds, args.max_violation, args.max_adapt_violation)
    print(json.dumps(out, default=str))


if __name__ == "__main__":
    main()
