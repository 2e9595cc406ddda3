"""What the study planner does to learning: two exported experiments that differ only in the planner.

``examples/planner-learning-study.yaml`` and ``examples/planner-learning-reference.yaml``
run CASRL with the same seeds, schedule and models; the only difference is the planner
(iCEM 80 -> 51 x 5 member-mean particles against CEM 500 x 20 sampled particles).  A seed
draws the same disturbance sequence in both arms, which this script checks from the
exports' episode parameters (and stops if they differ), so the comparison is paired by
seed: the paired t-test on the per-seed means (the unit the service uses; at 2 seeds it
has df = 1).  The mean of the per-(seed, episode) differences is printed beside it as a
description only: episodes of one run are not independent samples, so no interval is
given for it.  Welch's p on the per-seed means is printed for reference.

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

from service.results.significance import paired, welch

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


def episode_differences(a: dict, b: dict, phase: str, metric: str) -> dict:
    """Mean of the per-episode differences a - b over every (seed, episode) both have: descriptive, no interval."""
    diffs = [a[k][metric] - b[k][metric] for k in sorted(set(a) & set(b))
             if k[1] == phase and metric in a[k] and metric in b[k]]
    return {"episodes": len(diffs), "mean_difference": sum(diffs) / len(diffs) if diffs else None}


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
    shared = [k for k in sorted(set(sp) & set(rp)) if k[1] in ("adapt", "eval")]
    differ = [k for k in shared if sp[k].keys() != rp[k].keys() or not all(math.isclose(sp[k][p], rp[k][p]) for p in sp[k])]
    same, total = len(shared) - len(differ), len(shared)
    print(f"episodes in both arms (adapt + eval): {total}; with the same disturbance parameters: {same}")
    if differ:
        raise SystemExit(f"the arms did not run the same episodes (first: {differ[0]}): they cannot be paired")
    out: dict = {"pairs_with_same_parameters": same, "pairs": total, "phases": {}}
    for phase in ("adapt", "eval"):
        out["phases"][phase] = {}
        for metric in METRICS:
            a, b = per_seed(sv, phase, metric), per_seed(rv, phase, metric)
            by_seed = paired(a, b)
            row = {"study_per_seed": a, "reference_per_seed": b, "paired": by_seed.as_dict(),
                   "welch_p": welch(list(a.values()), list(b.values())).p,
                   "episode_differences": episode_differences(sv, rv, phase, metric)}
            out["phases"][phase][metric] = row
            print(f"{phase:5s} {metric:15s} study {a}  reference {b}  study - reference, paired by seed: "
                  f"{by_seed.difference} [{by_seed.ci_low}, {by_seed.ci_high}] p={by_seed.p} (n={by_seed.n}); "
                  f"per episode (descriptive): {row['episode_differences']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
