"""Summarise ``casrl train`` output directories: per phase, mean and spread over seeds.

Each run's episodes are averaged first (one number per seed), then the seeds: the
spread is the standard deviation across seeds, as in the service's /summary.

    python bench/summarize.py runs/seed0 runs/seed1 runs/seed2 [--phase adapt eval adapt:first5 adapt:last5]

A phase ``adapt:first5`` / ``adapt:last5`` keeps the first / last 5 episodes of the
phase (the prior constraint's effect early and late in adaptation).  ``ci95`` is the
Student-t 95 % interval of the mean over seeds.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from service.results.aggregate import spread


def per_seed(path: Path, phase: str, metric: str) -> float | None:
    base, _, window = phase.partition(":")
    recs = [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]
    recs = sorted((r for r in recs if r["phase"] == base), key=lambda r: r["episode"])
    if window.startswith("first"):
        recs = recs[: int(window[5:])]
    elif window.startswith("last"):
        recs = recs[-int(window[4:]):]
    vals = [r["metrics"][metric] for r in recs if r["metrics"].get(metric) is not None and math.isfinite(r["metrics"][metric])]
    return float(np.mean(vals)) if vals else None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--phase", nargs="+", default=["adapt", "eval"])
    ap.add_argument("--metrics", nargs="+", default=["return", "violation_rate", "mse_safe", "mse_unsafe", "planning_ms"])
    args = ap.parse_args()
    out: dict[str, dict] = {}
    for phase in args.phase:
        out[phase] = {}
        for metric in args.metrics:
            seeds = [v for v in (per_seed(r, phase, metric) for r in args.runs) if v is not None]
            st = spread(seeds)  # the service's own mean, sample std and Student-t band over seeds
            out[phase][metric] = m = {
                "n": st.n,
                "mean": None if st.mean is None else round(st.mean, 4),
                "std": None if st.std is None else round(st.std, 4),
                "per_seed": [round(v, 4) for v in seeds],
            }
            if st.ci_low is not None:
                m["ci95"] = [round(st.ci_low, 4), round(st.ci_high, 4)]
            print(f"{phase:12s} {metric:15s} n={m['n']} mean={m['mean']} std={m['std']} ci95={m.get('ci95')} seeds={m['per_seed']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
