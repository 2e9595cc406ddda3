"""Whether two exports' jobs of one method and seed recorded the same numbers, row by row.

    python bench/same_records.py EXPORT_A EXPORT_B [--method casrl] [--adapt-episodes 40]

Two studies whose schedules share their first episodes (a longer budget, a rerun on
another day) must repeat each other there bit for bit on one host kind; that is a free
reproducibility check. For every (method, seed) in both exports this compares the rows of
pre-training and of the first ``--adapt-episodes`` adaptive episodes (``metrics.csv``:
phase, episode, cell, name -> value), timing metrics left out, empty equal to empty. Which
metrics are compared and what "schedule order" is are the store's own rules for a replayed
record (``service.core.mending.compared`` and ``schedule_position``), so this check and the
store's divergence check agree on both. It prints the equal and differing counts and the
first differing row in schedule order. The last line is JSON.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from casrl.run import PHASES  # noqa: E402
from service.core.mending import compared, schedule_position  # noqa: E402

Key = tuple[int, int, str, str]  # phase's rank, episode, cell, name: sorts in schedule order


def rows_by_job(export: Path, adapt_episodes: int, method: str | None) -> dict[tuple[str, int], dict[Key, str]]:
    """(method, seed) -> the compared rows of its finished job, keyed in schedule order."""
    finished = {j["id"] for j in json.loads((export / "jobs.json").read_text()) if j["status"] == "finished"}
    out: dict[tuple[str, int], dict[Key, str]] = {}
    with open(export / "metrics.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if r["job_id"] not in finished or not compared(r["name"]) or (method and r["method"] != method):
                continue
            phase, episode = r["phase"], int(r["episode"])
            if phase == "eval" or (phase == "adapt" and episode >= adapt_episodes):
                continue
            out.setdefault((r["method"], int(r["seed"])), {})[(*schedule_position(phase, episode), r["cell"], r["name"])] = r["value"]
    return out


def compare(a: dict[Key, str], b: dict[Key, str]) -> dict[str, object]:
    keys = sorted(set(a) | set(b))
    differing = [k for k in keys if a.get(k) != b.get(k)]
    first = None
    if differing:
        k = differing[0]
        first = {"phase": PHASES[k[0]], "episode": k[1], "cell": k[2],
                 "name": k[3], "a": a.get(k), "b": b.get(k)}
    return {"rows": len(keys), "equal": len(keys) - len(differing), "differing": len(differing), "first_difference": first}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("a", type=Path, help="an export folder (casrl export)")
    ap.add_argument("b", type=Path, help="another export folder")
    ap.add_argument("--method", help="only this method")
    ap.add_argument("--adapt-episodes", type=int, default=40, help="compare adaptive episodes 0..N-1 (and all of pre-training)")
    args = ap.parse_args()
    ra = rows_by_job(args.a, args.adapt_episodes, args.method)
    rb = rows_by_job(args.b, args.adapt_episodes, args.method)
    out = {}
    for key in sorted(set(ra) & set(rb)):
        res = compare(ra[key], rb[key])
        out[f"{key[0]}/{key[1]}"] = res
        line = f"{key[0]:8s} seed {key[1]:3d}: {res['equal']} of {res['rows']} rows equal"
        if res["first_difference"]:
            d = res["first_difference"]
            line += f"; first difference {d['phase']} episode {d['episode']} {d['name']}{'@' + d['cell'] if d['cell'] else ''}: {d['a']} vs {d['b']}"
        print(line)
    if not out:
        print("no (method, seed) with a finished job in both exports")
    print(json.dumps({"adapt_episodes": args.adapt_episodes, "jobs": out}))


if __name__ == "__main__":
    main()
