"""What the study planner does to learning: two exported experiments that differ only in the planner.

``examples/planner-learning-study.yaml`` and ``examples/planner-learning-reference.yaml``
run CASRL with the same seeds, schedule and models; the only difference is the planner
(iCEM 80 -> 51 x 5 member-mean particles against CEM 500 x 20 sampled particles).  A seed
draws the same disturbance sequence in both arms, which this script checks from the
exports' episode parameters, so the comparison is paired: per (seed, episode) the
difference study - reference, then a Student-t interval over those differences.  Per-seed
means with Welch's test are printed too (the unit the service uses), though at 2 seeds
per arm only the paired view has any resolution.

    casrl export EXP_STUDY --out DIR_STUDY; casrl export EXP_REF --out DIR_REF
    python bench/planner_learning.py DIR_STUDY DIR_REF
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections import defaultdict
from pathlib import Path

from service.results.aggregate import spread
from service.results.significance import welch

METRICS = ("return", "violation_rate", "planning_ms", "wall_s")


def load(export: Path, method: str) -> tuple[dict[tuple[int, str, int], dict[str, float]], dict[tuple[int, str, int], dict]]:
    """(seed, phase, episode) -> {metric: value}, and -> the episode's disturbance parameters (finished jobs only)."""
    seeds = {j["id"]: int(j["seed"]) for j in json.loads((export / "jobs.json").read_text())
             if j["status"] == "finished" and j["method"] == method}
    values: dict[tuple[int, str, int], dict[str, float]] = defaultdict(dict)
    with (export / "metrics.csv").open() as fh:
        for r in csv.DictReader(fh):
            if r["job_id"] in seeds and r["name"] in METRICS and r["value"] not in ("", None):
                values[(seeds[r["job_id"]], r["phase"], int(r["episode"]))][r["name"]] = float(r["value"])
    params = {}
    with (export / "episodes.csv").open() as fh:
        for r in csv.DictReader(fh):
            if r["job_id"] in seeds:
                params[(seeds[r["job_id"]], r["phase"], int(r["episode"]))] = json.loads(r["params"] or "{}")
    return values, params


def paired(a: dict, b: dict, phase: str, metric: str) -> dict:
    """Mean of the per-episode differences a - b over every (seed, episode) both have, with its t interval."""
    diffs = [a[k][metric] - b[k][metric] for k in sorted(set(a) & set(b))
             if k[1] == phase and metric in a[k] and metric in b[k]]
    s = spread(diffs)
    return {"n_pairs": s.n, "mean_difference": s.mean, "ci": [s.ci_low, s.ci_high]}


def per_seed(values: dict, phase: str, metric: str) -> dict[int, float]:
    by_seed: dict[int, list[float]] = defaultdict(list)
    for (seed, ph, _), m in values.items():
        if ph == phase and metric in m:
            by_seed[seed].append(m[metric])
    return {s: sum(v) / len(v) for s, v in sorted(by_seed.items())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("study", type=Path, help="export of the study-planner arm")
    ap.add_argument("reference", type=Path, help="export of the reference-planner arm")
    ap.add_argument("--method", default="casrl")
    args = ap.parse_args()
    sv, sp = load(args.study, args.method)
    rv, rp = load(args.reference, args.method)
    shared = sorted(set(sp) & set(rp))
    same = sum(all(math.isclose(sp[k][p], rp[k][p]) for p in sp[k]) for k in shared if k[1] in ("adapt", "eval"))
    total = sum(1 for k in shared if k[1] in ("adapt", "eval"))
    print(f"episodes in both arms (adapt + eval): {total}; with the same disturbance parameters: {same}")
    out: dict = {"pairs_with_same_parameters": same, "pairs": total, "phases": {}}
    for phase in ("adapt", "eval"):
        out["phases"][phase] = {}
        for metric in METRICS:
            a, b = per_seed(sv, phase, metric), per_seed(rv, phase, metric)
            w = welch(list(a.values()), list(b.values()))
            row = {"study_per_seed": a, "reference_per_seed": b, "study_mean": w.mean_a, "reference_mean": w.mean_b,
                   "welch_p": w.p, "paired": paired(sv, rv, phase, metric)}
            out["phases"][phase][metric] = row
            print(f"{phase:5s} {metric:15s} study {a}  reference {b}  paired study-reference {row['paired']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
