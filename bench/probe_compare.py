"""Two probe experiments (one variant each) compared by seed, with the service's own statistics.

    python bench/probe_compare.py BASE VARIANT [--method casrl] [--base-method pets] [--database-url URL]
                                  [--alpha 0.1] [--max-violation 0.02]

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
paired normalized evaluation return is higher at p < alpha over >= 3 seeds and the
variant's evaluation violation rate is <= max-violation.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

from service.core.db import Database
from service.results.cache import MetricCache
from service.results.experiment_refs import open_experiments
from service.results.significance import paired
from service.results.summary import seed_stats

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("base")
    ap.add_argument("variant")
    ap.add_argument("--method", default="casrl")
    ap.add_argument("--base-method", help="the method read in BASE (default: --method)")
    ap.add_argument("--database-url")
    ap.add_argument("--alpha", type=float, default=0.1)
    ap.add_argument("--max-violation", type=float, default=0.02)
    args = ap.parse_args()
    base_method = args.base_method or args.method
    base_refs, variant_refs = args.base.split(","), args.variant.split(",")
    with tempfile.TemporaryDirectory() as scratch:
        try:
            db, ids = open_experiments(base_refs + variant_refs, args.database_url, Path(scratch))
        except ValueError as exc:
            raise SystemExit(str(exc)) from None
        base_ids, variant_ids = ",".join(ids[:len(base_refs)]), ",".join(ids[len(base_refs):])
        a, b = per_seed(db, variant_ids, args.method), per_seed(db, base_ids, base_method)
        db.engine.dispose()
    out: dict[str, Any] = {"base": args.base, "variant": args.variant, "method": args.method, "base_method": base_method}
    for name in STATS:
        test = paired(a[name], b[name]).as_dict()
        out[name] = {"variant_by_seed": a[name], "base_by_seed": b[name], **test}
        print(f"{name:24s} n={test['n']} variant-base={test['difference']} [{test['ci_low']}, {test['ci_high']}] p={test['p']}")
    n = out["normalized_return"]
    vio = [v for v in a["eval_violation_rate"].values() if v is not None]
    adopt = bool(n["n"] >= 3 and n["difference"] is not None and n["difference"] > 0 and n["p"] is not None
                 and n["p"] < args.alpha and vio and sum(vio) / len(vio) <= args.max_violation)
    out["decision"] = {"rule": f"paired normalized eval return higher at p < {args.alpha} over >= 3 seeds, "
                       f"variant mean eval violation rate <= {args.max_violation}", "adopt_as_candidate": adopt}
    print(json.dumps(out, default=str))


if __name__ == "__main__":
    main()
