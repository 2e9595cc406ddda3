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


#: two-sided 95 % Student-t quantiles by degrees of freedom (n - 1 seeds)
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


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
            out[phase][metric] = {
                "n": len(seeds),
                "mean": round(float(np.mean(seeds)), 4) if seeds else None,
                "std": round(float(np.std(seeds, ddof=1)), 4) if len(seeds) > 1 else None,
                "per_seed": [round(v, 4) for v in seeds],
            }
            m = out[phase][metric]
            if m["std"] is not None:
                half = T95.get(m["n"] - 1, 1.96) * m["std"] / math.sqrt(m["n"])
                m["ci95"] = [round(m["mean"] - half, 4), round(m["mean"] + half, 4)]
            print(f"{phase:12s} {metric:15s} n={m['n']} mean={m['mean']} std={m['std']} ci95={m.get('ci95')} seeds={m['per_seed']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
