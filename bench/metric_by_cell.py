"""One recorded metric's mean by method, phase and evaluation cell, read from an export.

    python bench/metric_by_cell.py EXPORT_DIR NAME [NAME ...] [--method casrl] [--phase eval]

A probe's rule often reports a diagnostic beside its verdict (the evidence gate's weight
``evidence_w`` by cell, say): this reads it from the export's ``metrics.csv`` the same way
for every batch, so the number in ``docs/probes.md`` comes from the committed raw rows.
Each line is the mean over the seeds' per-seed means (every seed weighs the same), with
the per-seed means beside it; non-finite or empty values are left out and counted.
"""

from __future__ import annotations

import argparse
import csv
import math
from collections import defaultdict
from pathlib import Path


def per_seed_means(rows: list[dict[str, str]], name: str) -> dict[tuple[str, str, str], dict[int, list[float]]]:
    """(method, phase, cell) -> seed -> the finite values of ``name``."""
    out: dict[tuple[str, str, str], dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["name"] != name or r["value"] in ("", "None", "nan"):
            continue
        v = float(r["value"])
        if math.isfinite(v):
            out[(r["method"], r["phase"], r["cell"] or "-")][int(r["seed"])].append(v)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("export", type=Path, help="a folder written by `casrl export`")
    ap.add_argument("names", nargs="+", help="metric names, as in metrics.csv")
    ap.add_argument("--method", help="only this method")
    ap.add_argument("--phase", help="only this phase (pretrain, adapt, eval)")
    args = ap.parse_args()
    with open(args.export / "metrics.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh)
                if (args.method is None or r["method"] == args.method) and (args.phase is None or r["phase"] == args.phase)]
    print(f"# {args.export.name}: mean over seeds of each seed's mean (n seeds), per-seed means in seed order")
    for name in args.names:
        table = per_seed_means(rows, name)
        if not table:
            print(f"{name}: no finite values")
        for (method, phase, cell), by_seed in sorted(table.items()):
            means = {s: sum(v) / len(v) for s, v in sorted(by_seed.items())}
            overall = sum(means.values()) / len(means)
            seeds = " ".join(f"{s}:{m:.4g}" for s, m in means.items())
            print(f"{name:16s} {method:10s} {phase:8s} cell {cell:8s} {overall:.4g} (n={len(means)})  {seeds}")


if __name__ == "__main__":
    main()
