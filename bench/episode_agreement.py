"""Do a seed's evaluation episodes at one cell agree? Per-episode normalized returns from an export.

    python bench/episode_agreement.py EXPORT_DIR [--method casrl] [--threshold 0.5] [--feasible-min 100]

With several evaluation episodes per cell, each episode is read against the oracle's
return on the same episode: the service's own ``normalized_return``, read from the export
imported into a throwaway store, so episodes whose oracle return is below ``--feasible-min``
are left out the way every other figure leaves them out.  An episode succeeds when its ratio is >= ``--threshold``.  For each cell it
prints every seed's ratios and whether its episodes agree (all succeed or all fail), then
how many seeds agree: when they mostly agree, success is a property of the trained model;
when they do not, one episode per cell measures the episode's luck as much as the method.
The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.results.cache import MetricCache  # noqa: E402
from service.results.experiment_refs import open_or_exit  # noqa: E402
from service.results.ceiling import FEASIBLE_MIN  # noqa: E402
from service.results.jobs import column_rows, read_columns  # noqa: E402

KEY = ("eval", "normalized_return")


def ratios(export: Path, method: str, feasible_min: float) -> dict[str, dict[int, list[float]]]:
    """cell -> seed -> the normalized returns of ``method``'s feasible evaluation episodes, in episode order.

    The ratios are the service's own (``service.results.ceiling``): the export is imported into a
    throwaway store and read as the API reads it.
    """
    with tempfile.TemporaryDirectory() as scratch:
        db, (exp,) = open_or_exit([str(export)], None, Path(scratch))
        with db.read() as s:
            jobs, snap = read_columns(s, MetricCache(), exp, [KEY], feasible_min)
        db.engine.dispose()
    used = [j for j in jobs if j.method == method]
    rows, v = column_rows(snap.columns[KEY], snap, used)
    out: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for i in np.lexsort((v.episode, rows)):  # seed by seed, each in episode order
        if np.isfinite(v.value[i]):
            out[snap.cell_ids[v.cell[i]]][used[rows[i]].seed].append(float(v.value[i]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("export", type=Path, help="a folder written by `casrl export`, with oracle jobs at the same seeds")
    ap.add_argument("--method", default="casrl")
    ap.add_argument("--threshold", type=float, default=0.5, help="an episode succeeds at this share of the oracle's return")
    ap.add_argument("--feasible-min", type=float, default=FEASIBLE_MIN, help="episodes whose oracle return is lower are left out")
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
