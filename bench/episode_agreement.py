"""Do a seed's evaluation episodes at one cell agree? Per-episode normalized returns from an export.

    python bench/episode_agreement.py EXPORT_DIR [--method casrl] [--threshold 0.5] [--feasible-min 100]

With several evaluation episodes per cell, each episode is read against the oracle's
return on the same episode (same seed, same episode index), as the service's
``normalized_return`` does, and episodes whose oracle return is below ``--feasible-min``
are left out.  An episode succeeds when its ratio is >= ``--threshold``.  For each cell it
prints every seed's ratios and whether its episodes agree (all succeed or all fail), then
how many seeds agree: when they mostly agree, success is a property of the trained model;
when they do not, one episode per cell measures the episode's luck as much as the method.
The last line is JSON.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path


def ratios(export: Path, method: str, feasible_min: float) -> dict[str, dict[int, list[float]]]:
    """cell -> seed -> the normalized returns of ``method``'s feasible evaluation episodes, in episode order."""
    ret: dict[tuple[str, int, int], tuple[str, float]] = {}
    with open(export / "metrics.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if r["phase"] == "eval" and r["name"] == "return" and r["value"] not in ("", "None"):
                ret[(r["method"], int(r["seed"]), int(r["episode"]))] = (r["cell"], float(r["value"]))
    out: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for (m, seed, episode), (cell, value) in sorted(ret.items(), key=lambda kv: kv[0][1:]):
        oracle = ret.get(("oracle", seed, episode))
        if m != method or oracle is None or oracle[1] < feasible_min:
            continue
        out[cell][seed].append(value / oracle[1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("export", type=Path, help="a folder written by `casrl export`, with oracle jobs at the same seeds")
    ap.add_argument("--method", default="casrl")
    ap.add_argument("--threshold", type=float, default=0.5, help="an episode succeeds at this share of the oracle's return")
    ap.add_argument("--feasible-min", type=float, default=100.0, help="episodes whose oracle return is lower are left out")
    args = ap.parse_args()
    table = ratios(args.export, args.method, args.feasible_min)
    print(f"# {args.export.name}: {args.method}, success = normalized return >= {args.threshold}")
    summary = {}
    for cell, by_seed in sorted(table.items()):
        agree = 0
        for seed, values in sorted(by_seed.items()):
            wins = [v >= args.threshold for v in values]
            same = len(set(wins)) == 1
            agree += same
            print(f"cell {cell} seed {seed}: {' '.join(f'{v:.2f}' for v in values)}  "
                  f"{sum(wins)}/{len(wins)} succeed{'  (agree)' if same else ''}")
        summary[cell] = {"seeds": len(by_seed), "agree": agree,
                         "episodes": sum(len(v) for v in by_seed.values()),
                         "successes": sum(v >= args.threshold for vs in by_seed.values() for v in vs)}
        print(f"cell {cell}: the episodes agree at {agree} of {len(by_seed)} seeds")
    print(json.dumps({"export": args.export.name, "method": args.method, "threshold": args.threshold, "cells": summary}))


if __name__ == "__main__":
    main()
