"""Latency of the curves and heatmap endpoints on a large experiment: p95 under 100 ms.

Builds an experiment of ``--jobs`` jobs (4 methods x seeds) with ``--episodes`` adaptive
episodes and a 5x5x5 evaluation grid each, every episode carrying the library's 8
metrics (500,000 metric rows at the defaults), written through the store's own write
path into SQLite.  Then a real uvicorn server answers ``GET /experiments/{id}/curves``
and ``/heatmap`` over HTTP:

* ``cold``: the first request, which reads the metric from the table;
* ``warm``: repeated requests with nothing new;
* ``live``: while a writer appends one episode per job round-robin, as 100 running
  jobs would (every request then has new events to apply);
* ``baseline``: the same requests with the metric cache disabled, i.e. the table read
  on every request; the ratio is baseline p95 / cached p95.

Usage: ``python bench/results.py [--jobs 100] [--episodes 500] [--requests 60] [--db PATH]``
(``--db`` keeps the populated database for a rerun).  The last line is a JSON object.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import socket  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import uvicorn  # noqa: E402

from casrl.registry import disturbance_space  # noqa: E402
from casrl.sinks import METRIC_NAMES  # noqa: E402
from service.api.app import create_app  # noqa: E402
from service.results.cache import MetricCache  # noqa: E402
from service.core.settings import Settings  # noqa: E402
from service.experiments.spec import ExperimentSpec  # noqa: E402
from service.experiments.submit import create_experiment  # noqa: E402
from service.core import jobs as transitions  # noqa: E402
from service.core import queries  # noqa: E402
from service.core.db import Database, get_engine, migrate  # noqa: E402
from service.core.records import write_records  # noqa: E402

TARGET_P95_MS = 100.0
METHODS = ["casrl", "pets", "maml", "pcpo"]


def _records(rng: np.random.Generator, phase: str, episodes: range, cells: list | None = None) -> list[dict]:
    out = []
    for i in episodes:
        cell = cells[i] if cells else None
        metrics = {n: float(rng.normal()) for n in METRIC_NAMES}
        out.append({"phase": phase, "episode": i, "cell": cell.cell if cell else None,
                    "params": dict(cell.params) if cell else {}, "metrics": metrics})
    return out


def populate(db: Database, jobs: int, episodes: int, grid: int) -> str:
    seeds = max(1, jobs // len(METHODS))
    spec = ExperimentSpec.model_validate({"name": "bench", "env": "cartpole", "methods": METHODS, "seeds": seeds,
                                          "episodes": episodes, "grid": {"size": grid}})
    with db.write() as s:
        created = create_experiment(s, spec, Settings())
    cells = disturbance_space("cartpole").grid(grid)
    rng = np.random.default_rng(0)
    for d in created.deliveries:
        with db.write() as s:
            transitions.claim(s, d.job_id, 1, "bench")
            write_records(s, created.experiment.id, d.job_id, _records(rng, "adapt", range(episodes)))
            write_records(s, created.experiment.id, d.job_id, _records(rng, "eval", range(len(cells)), cells))
    return created.experiment.id


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.array(xs), q))


def measure(http: httpx.Client, path: str, n: int, params: dict) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        r = http.get(path, params=params)
        out.append(1000 * (time.perf_counter() - t0))
        r.raise_for_status()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--grid", type=int, default=5, help="points per axis of the 3-D evaluation grid")
    ap.add_argument("--requests", type=int, default=60, help="requests per endpoint and scenario")
    ap.add_argument("--db", type=Path, default=None, help="SQLite file to build (or reuse)")
    args = ap.parse_args()

    tmp = tempfile.TemporaryDirectory()
    path = args.db or Path(tmp.name) / "bench.db"
    url = f"sqlite:///{path}"
    reuse = path.exists()
    migrate(get_engine(url))
    db = Database.from_url(url)
    t0 = time.perf_counter()
    if reuse:
        with db.read() as s:
            exp_id = queries.list_experiments(s, 1)[0][0].id
    else:
        exp_id = populate(db, args.jobs, args.episodes, args.grid)
    build_s = time.perf_counter() - t0
    with db.read() as s:
        jobs = queries.job_states(s, exp_id)
        rows = sum(queries.metric_count(s, j.id) for j in jobs)

    settings = Settings(database_url=url, redis_url="redis://127.0.0.1:1/0", artifact_url=str(Path(tmp.name) / "art"),
                        api_reaper=False)
    app = create_app(settings)
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)

    print(f"python {platform.python_version()}, {platform.machine()}, os.cpu_count()={os.cpu_count()}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    print(f"config: {len(jobs)} jobs x {args.episodes} adaptive episodes + {args.grid}^3 eval cells, "
          f"{len(METRIC_NAMES)} metrics per episode = {rows:,} metric rows, SQLite (WAL), "
          f"{'reused' if reuse else 'built'} in {build_s:.1f} s")
    print("threads: uvicorn event loop + anyio worker threads (sync endpoints, limit 40); 1 client thread; "
          "1 writer thread in the live scenario")
    endpoints = {
        "curves": (f"/experiments/{exp_id}/curves", {"metric": "return", "phase": "adapt"}),
        "heatmap": (f"/experiments/{exp_id}/heatmap", {"metric": "return"}),
    }
    results: dict[str, dict[str, float]] = {}
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as http:
        for name, (p, q) in endpoints.items():
            cold = measure(http, p, 1, q)[0]
            warm = measure(http, p, args.requests, q)
            results[name] = {"cold_ms": cold, "warm_p50_ms": _pct(warm, 50), "warm_p95_ms": _pct(warm, 95)}

        stop = threading.Event()
        written = [0]

        def writer() -> None:
            rng = np.random.default_rng(1)
            k = 0
            while not stop.is_set():
                job = jobs[k % len(jobs)]
                episode = args.episodes + k // len(jobs)
                with db.write() as s:
                    write_records(s, exp_id, job.id, _records(rng, "adapt", range(episode, episode + 1)))
                written[0] += 1
                k += 1
                time.sleep(0.01)

        w = threading.Thread(target=writer, daemon=True)
        w.start()
        for name, (p, q) in endpoints.items():
            live = measure(http, p, args.requests, q)
            results[name].update({"live_p50_ms": _pct(live, 50), "live_p95_ms": _pct(live, 95)})
        stop.set()
        w.join()

        app.state.ctx.metric_cache = MetricCache(enabled=False)  # the baseline: read the table every time
        for name, (p, q) in endpoints.items():
            base = measure(http, p, max(10, args.requests // 3), q)
            results[name].update({"baseline_p50_ms": _pct(base, 50), "baseline_p95_ms": _pct(base, 95)})
            results[name]["baseline_ratio_p95"] = results[name]["baseline_p95_ms"] / results[name]["live_p95_ms"]
    server.should_exit = True
    thread.join(timeout=10)

    for name, r in results.items():
        print(f"{name:8s} cold {r['cold_ms']:7.1f} ms | warm p50 {r['warm_p50_ms']:6.1f} p95 {r['warm_p95_ms']:6.1f} ms | "
              f"live p50 {r['live_p50_ms']:6.1f} p95 {r['live_p95_ms']:6.1f} ms | "
              f"no cache p50 {r['baseline_p50_ms']:6.1f} p95 {r['baseline_p95_ms']:6.1f} ms "
              f"(x{r['baseline_ratio_p95']:.1f} the live p95)")
    worst = max(max(r["warm_p95_ms"], r["live_p95_ms"]) for r in results.values())
    print(f"live writer appended {written[0]} episodes during the live scenario")
    print(f"target: p95 < {TARGET_P95_MS:.0f} ms (warm and live): {'met' if worst < TARGET_P95_MS else 'MISSED'} "
          f"(worst p95 {worst:.1f} ms)")
    print(json.dumps({"bench": "results", "jobs": len(jobs), "episodes": args.episodes, "metric_rows": rows,
                      "requests": args.requests, "target_p95_ms": TARGET_P95_MS, "worst_p95_ms": worst,
                      "met": worst < TARGET_P95_MS, **{f"{k}_{m}": round(v, 2) for k, r in results.items() for m, v in r.items()},
                      "live_episodes_written": written[0]}))


if __name__ == "__main__":
    main()
