"""Summarise ``casrl train`` output directories: per phase, mean and spread over seeds.

Each run's episodes are averaged first (one number per seed), then the seeds: the
spread is the standard deviation across seeds, as in the service's /summary.

    python bench/summarize.py runs/seed0 runs/seed1 runs/seed2 [--phase adapt eval]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def per_seed(path: Path, phase: str, metric: str) -> float | None:
    vals = []
    for line in (path / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        v = rec["metrics"].get(metric)
        if rec["phase"] == phase and v is not None and math.isfinite(v):
            vals.append(v)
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
            print(f"{phase:8s} {metric:15s} n={m['n']} mean={m['mean']} std={m['std']} seeds={m['per_seed']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
