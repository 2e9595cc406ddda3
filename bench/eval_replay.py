"""A finished job's evaluation played again from its checkpoint: in lockstep, in sequence, and as recorded.

    python bench/eval_replay.py EXPORT_DIR JOB_ID CHECKPOINT [--feasible-only] [--modes lockstep sequential]

``EXPORT_DIR`` is the experiment's export (``casrl export``: the job's RunSpec, its recorded
evaluation returns, and the oracle's at the same seed), ``CHECKPOINT`` the job's checkpoint
taken when its adaptive phase ended (``ckpt-N.pt`` with N = pre-training + adaptive
episodes, from the artifact store).  The evaluation is frozen-model work, so from that
checkpoint:

* ``lockstep`` (``casrl.run.run_lockstep``, the path a job with ``eval.lockstep`` runs) must
  give the recorded returns bit for bit: a check that the study's records are the code's;
* ``sequential`` (``casrl.run.run_episode`` per cell, the method's own random stream) is a
  fresh draw of the same evaluation: per cell it may differ (CEM noise decides a swing-up),
  and over cells and seeds it must have the same distribution.

It prints each cell's recorded, replayed and oracle return, each mode's mean normalized
return over the cells played, and one JSON line.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from casrl import RunSpec  # noqa: E402
from casrl.checkpoint import decode_state  # noqa: E402
from casrl.registry import make_env, make_task, method_class  # noqa: E402
from casrl.run import build_schedule, resolve_config, run_episode, run_lockstep  # noqa: E402

FEASIBLE_MIN = 100.0


def eval_returns(export: Path) -> dict[tuple[str, str, int], dict[str, float]]:
    """(job id, method, seed) -> cell -> evaluation return, every job's, in one read of ``metrics.csv``."""
    out: dict[tuple[str, str, int], dict[str, float]] = {}
    with (export / "metrics.csv").open() as f:
        for r in csv.DictReader(f):
            if r["phase"] == "eval" and r["name"] == "return":
                out.setdefault((r["job_id"], r["method"], int(r["seed"])), {})[r["cell"]] = float(r["value"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("export", type=Path)
    ap.add_argument("job")
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--feasible-only", action="store_true", help="only the cells where the oracle returns >= 100")
    ap.add_argument("--modes", nargs="+", default=["lockstep", "sequential"], choices=["lockstep", "sequential"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    job = next((j for j in json.loads((args.export / "jobs.json").read_text()) if j["id"] == args.job), None)
    if job is None:
        raise SystemExit(f"{args.job}: not in {args.export / 'jobs.json'}")
    spec = RunSpec.model_validate(job["run_spec"])
    cfg = resolve_config(spec)
    returns = eval_returns(args.export)
    recorded = next((v for (job_id, _, _), v in returns.items() if job_id == args.job), {})
    oracle = next((v for (_, method, seed), v in returns.items() if method == "oracle" and seed == spec.seed), {})
    cls = method_class(spec.method)
    plans = [p for p in build_schedule(cfg, spec.env, spec.seed, cls.pretrains) if p.phase == "eval"
             and (not args.feasible_only or oracle.get(p.cell, 0.0) >= FEASIBLE_MIN)]
    blob = args.checkpoint.read_bytes()
    print(f"job {args.job}: {spec.method} seed {spec.seed}, {len(plans)} cells, checkpoint {args.checkpoint.name}, "
          f"eval.lockstep={cfg.eval.lockstep}")

    def fresh() -> Any:
        m = cls(cfg, make_task(spec.env, cfg.env.episode_steps), torch.device("cpu"), spec.seed)
        m.load_state_dict(decode_state(blob, args.checkpoint.name)["method"])
        return m

    played: dict[str, list[float]] = {}
    seconds: dict[str, float] = {}
    for mode in args.modes:
        method, t0 = fresh(), time.process_time()
        if mode == "lockstep":
            recs = run_lockstep([make_env(spec.env, cfg.env.episode_steps) for _ in plans], method, plans, spec.seed, None)
        else:
            env = make_env(spec.env, cfg.env.episode_steps)
            recs = [run_episode(env, method, p, None) for p in plans]
        seconds[mode] = time.process_time() - t0
        played[mode] = [float(r["metrics"]["return"]) for r in recs]
    print(f"{'cell':>6s} {'recorded':>9s} " + " ".join(f"{m:>10s}" for m in args.modes) + f" {'oracle':>7s}")
    for i, p in enumerate(plans):
        print(f"{p.cell:>6s} {recorded.get(p.cell, float('nan')):9.1f} "
              + " ".join(f"{played[m][i]:10.1f}" for m in args.modes) + f" {oracle.get(p.cell, float('nan')):7.1f}")

    def normalized(values: list[float]) -> float | None:
        ok = [(v, oracle[p.cell]) for v, p in zip(values, plans) if oracle.get(p.cell, 0.0) >= FEASIBLE_MIN]
        return float(np.mean([v / o for v, o in ok])) if ok else None

    out = {
        "benchmark": "eval_replay", "job": args.job, "method": spec.method, "seed": spec.seed, "cells": [p.cell for p in plans],
        "recorded": [recorded.get(p.cell) for p in plans], **played,
        "normalized": {"recorded": normalized([recorded.get(p.cell, float("nan")) for p in plans]),
                       **{m: normalized(v) for m, v in played.items()}},
        "lockstep_equals_recorded": ("lockstep" in played and played["lockstep"] == [recorded.get(p.cell) for p in plans]),
        "cpu_s": {m: round(s, 1) for m, s in seconds.items()},
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
