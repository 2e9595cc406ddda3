"""``bench/study_table.py`` on the committed casrl-v2 export: the study's table from its raw records.

The study's verdict is read from this script, so it is checked against the same numbers
computed by hand from the export's ``metrics.csv``: per seed, the mean over the evaluation
cells whose oracle return is at least 100 of (method's return / oracle's), and per window
the same over the adaptive episodes.  The export holds the oracle at seeds 0-4 and PETS at
seeds 0 and 1 (more as the study finishes), which is enough to compare PETS with the oracle.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from svc_helpers import ROOT

STUDY = ROOT / "docs" / "data" / "casrl-v2"


def table(*args: str, study: Path = STUDY) -> tuple[int, dict, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "study_table.py"), str(study), *args],
                         capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    lines = out.stdout.strip().splitlines()
    return out.returncode, (json.loads(lines[-1]) if out.returncode == 0 and lines else {}), out.stdout + out.stderr


def by_hand(method: str, phase: str, episodes: range | None = None) -> dict[int, float]:
    """Per seed: mean of return / oracle return over the feasible episodes (oracle >= 100)."""
    ret: dict[tuple[str, int, int, str], float] = {}
    finished = {j["id"] for j in json.loads((STUDY / "jobs.json").read_text()) if j["status"] == "finished"}
    with (STUDY / "metrics.csv").open() as f:
        for r in csv.DictReader(f):
            if r["name"] == "return" and r["phase"] == phase and r["job_id"] in finished:
                ret[(r["method"], int(r["seed"]), int(r["episode"]), r["cell"])] = float(r["value"])
    ratios: dict[int, list[float]] = defaultdict(list)
    for (m, seed, ep, cell), v in ret.items():
        oracle = ret.get(("oracle", seed, ep, cell))
        if m == method and oracle is not None and oracle >= 100.0 and (episodes is None or ep in episodes):
            ratios[seed].append(v / oracle)
    return {s: sum(x) / len(x) for s, x in ratios.items()}


def test_the_table_is_the_export_read_by_hand() -> None:
    rc, out, text = table("--method", "pets", "--base-method", "oracle", "--windows", "1-20", "21-40")
    assert rc == 0, text
    rows = out["rows"]["normalized_return"]
    expect = by_hand("pets", "eval")
    assert len(expect) >= 2
    got = {int(k): v for k, v in rows["pets"].items()}
    assert got.keys() == expect.keys() and all(abs(got[s] - expect[s]) < 1e-9 for s in expect), (got, expect)
    assert all(v == pytest.approx(1.0) for v in rows["oracle"].values())
    assert rows["paired"]["n"] == len(expect) and rows["paired"]["difference"] < 0
    assert not out["primary_beats"]  # PETS does not beat the planner on the true dynamics
    for name, episodes in (("1-20", range(0, 20)), ("21-40", range(20, 40))):
        window = {int(k): v for k, v in out["windows"]["pets"][name]["normalized_return"].items()}
        hand = by_hand("pets", "adapt", episodes)
        assert all(abs(window[s] - hand[s]) < 1e-9 for s in hand), (name, window, hand)
    assert "| 21-40 | pets |" in text


def test_a_method_without_finished_jobs_says_so() -> None:
    rc, out, text = table("--method", "maml")
    assert rc == 0, text
    assert out["missing"] == ["maml"] and "no comparison yet" in text


def test_the_committed_verdict_is_rebuilt() -> None:
    """docs/probes.md's outcome of the casrl-v2 study, from the export by the one command."""
    rc, out, text = table()
    assert rc == 0, text
    prim = out["rows"]["normalized_return"]["paired"]
    assert prim["n"] == 5 and abs(prim["difference"] - (-0.004)) < 0.001 and abs(prim["p"] - 0.917) < 0.01, prim
    assert not out["primary_beats"] and out["bounds"]["within"]
    expect = by_hand("casrl", "eval")
    got = {int(k): v for k, v in out["rows"]["normalized_return"]["casrl"].items()}
    assert all(abs(got[s] - expect[s]) < 1e-9 for s in expect) and len(expect) == 5


PROBES = ROOT / "docs" / "data" / "probes"


def test_pooled_exports_keep_each_seeds_numbers_and_refuse_another_configuration() -> None:
    """PETS's batch-3 and batch-6 probe arms are one configuration at seeds 3-7 and 8-12."""
    alone = {}
    for name in ("b3-pets", "b6-pets"):
        rc, out, text = table("--method", "pets", "--base-method", "oracle", study=PROBES / name)
        assert rc == 0, text
        alone.update(out["rows"]["normalized_return"]["pets"])
    rc, out, text = table("--method", "pets", "--base-method", "oracle", "--pool", str(PROBES / "b6-pets"),
                          study=PROBES / "b3-pets")
    assert rc == 0, text
    assert out["rows"]["normalized_return"]["pets"] == alone and out["rows"]["normalized_return"]["paired"]["n"] == 10
    assert sorted({v for by_seed in out["source"].values() for v in by_seed.values()}) == sorted(out["experiment"].split("+"))
    # another budget is another configuration; the same seeds twice are refused
    rc, _, text = table("--pool", str(ROOT / "docs" / "data" / "casrl-budget"))
    assert rc != 0 and "differs" in text
    rc, _, text = table("--method", "pets", "--base-method", "oracle", "--pool", str(PROBES / "b3-pets"),
                        study=PROBES / "b3-pets")
    assert rc != 0 and "in both exports" in text


def test_a_pool_can_take_named_methods_only() -> None:
    """Batch 6's H1 arm read against its PETS arm, which ran as its own experiment at the same seeds: the
    pooled table is the comparison docs/probes.md records for batch 6 (+0.264, p = 0.028)."""
    arm = PROBES / "b6-replay-pretrain"
    rc, _, text = table("--pool", str(PROBES / "b6-replay-pretrain-no-prior"), study=arm)
    assert rc != 0 and "differs" in text  # that arm's CASRL is another configuration
    rc, out, text = table("--pool", f"{PROBES / 'b6-pets'}:pets", study=arm)
    assert rc == 0, text
    prim = out["rows"]["normalized_return"]["paired"]
    assert prim["n"] == 5 and abs(prim["difference"] - 0.264) < 0.001 and abs(prim["p"] - 0.028) < 0.001, prim
    assert set(out["source"]) == {"casrl", "oracle", "pets"}
    assert set(out["source"]["pets"].values()) != set(out["source"]["casrl"].values())
    rc, _, text = table("--pool", f"{PROBES / 'b6-pets'}:maml", study=arm)
    assert rc != 0 and "none of maml" in text


def test_batch_14s_table_is_one_command() -> None:
    """H8's CASRL read against casrl-v3's PETS jobs at the same seeds (docs/probes.md, batch 14)."""
    data = ROOT / "docs" / "data"
    rc, out, text = table("--pool", f"{data / 'casrl-v3'}:pets", f"{data / 'casrl-budget'}:pets",
                          study=data / "casrl-v3-prior-until")
    assert rc == 0, text
    prim = out["rows"]["normalized_return"]["paired"]
    assert prim["n"] == 5 and abs(prim["difference"] - 0.268) < 0.001 and abs(prim["p"] - 0.025) < 0.001, prim
    assert out["primary_beats"] and out["bounds"]["within"]
