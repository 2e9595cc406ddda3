"""``bench/probe_compare.py`` on the committed probe exports: one batch, a pool, a refused pool, and folders read directly.

The probes' decisions are read from this script, so it is tested on the real records
it decided from: batches 1 (seeds 0-2) and 3 (seeds 3-7), default and H1 arms, each
experiment with its own oracle jobs, imported into a fresh SQLite store.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service.core import db as dbmod
from service.core.db import Database, migrate
from service.results.transfer import import_export
from svc_helpers import ROOT

PROBES = ROOT / "docs" / "data" / "probes"
ARMS = ("b1-default", "b1-replay-pretrain", "b3-default", "b3-replay-pretrain")


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, str]]:
    url = f"sqlite:///{tmp_path_factory.mktemp('probes') / 'casrl.db'}"
    migrate(dbmod.get_engine(url))
    db = Database.from_url(url)
    return url, {arm: import_export(db, PROBES / arm).experiment_id for arm in ARMS}


def compare(url: str | None, base: str, variant: str, *extra: str) -> tuple[int, dict]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    store = ["--database-url", url] if url else []
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "probe_compare.py"), base, variant, *store, *extra],
                         capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    last = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr.strip().splitlines()[-1]
    return out.returncode, (json.loads(last) if out.returncode == 0 else {"error": last})


def test_a_pool_of_batches_is_the_union_of_their_seeds(store: tuple[str, dict[str, str]]) -> None:
    url, ids = store
    rc1, b1 = compare(url, ids["b1-default"], ids["b1-replay-pretrain"])
    rc3, b3 = compare(url, ids["b3-default"], ids["b3-replay-pretrain"])
    rcp, pool = compare(url, f"{ids['b1-default']},{ids['b3-default']}",
                        f"{ids['b1-replay-pretrain']},{ids['b3-replay-pretrain']}")
    assert rc1 == rc3 == rcp == 0, (b1, b3, pool)
    # the committed decisions: batch 1 not adopted (p = 0.135 at n = 3), batch 3 adopted (p = 0.010 at n = 5)
    assert b1["normalized_return"]["n"] == 3 and not b1["decision"]["adopt_as_candidate"]
    assert b3["normalized_return"]["n"] == 5 and b3["decision"]["adopt_as_candidate"]
    assert abs(b3["normalized_return"]["p"] - 0.010) < 0.0015, b3["normalized_return"]
    n = pool["normalized_return"]
    assert n["n"] == 8
    assert {int(k): v for k, v in n["variant_by_seed"].items()} == {
        int(k): v for part in (b1, b3) for k, v in part["normalized_return"]["variant_by_seed"].items()}
    assert sorted(int(k) for k in n["base_by_seed"]) == list(range(8))


def test_a_pool_holding_one_seed_twice_is_refused(store: tuple[str, dict[str, str]]) -> None:
    url, ids = store
    rc, out = compare(url, f"{ids['b3-default']},{ids['b3-replay-pretrain']}", ids["b1-default"])
    assert rc != 0 and "already in the pool" in out["error"], out


def test_export_folders_are_read_as_the_ids_of_one_store(store: tuple[str, dict[str, str]]) -> None:
    """A committed batch is compared by one command, and gives the numbers its imported ids give."""
    url, ids = store
    rc_ids, by_ids = compare(url, f"{ids['b1-default']},{ids['b3-default']}", ids["b3-replay-pretrain"])
    rc_dirs, by_dirs = compare(None, f"{PROBES / 'b1-default'},{PROBES / 'b3-default'}", str(PROBES / "b3-replay-pretrain"))
    assert rc_ids == rc_dirs == 0, (by_ids, by_dirs)
    for name in ("normalized_return", "eval_violation_rate", "violation_rate"):
        assert by_dirs[name]["n"] == 5 and by_dirs[name]["difference"] == by_ids[name]["difference"], name
    assert by_dirs["decision"] == by_ids["decision"]


def test_folders_and_ids_are_not_mixed(store: tuple[str, dict[str, str]]) -> None:
    url, ids = store
    rc, out = compare(url, str(PROBES / "b3-default"), ids["b3-replay-pretrain"])
    assert rc != 0 and "not export folders" in out["error"] and ids["b3-replay-pretrain"] in out["error"], out


def test_a_missing_folder_is_named() -> None:
    rc, out = compare(None, str(PROBES / "b3-defualt"), str(PROBES / "b3-replay-pretrain"))
    assert rc != 0 and "no such export folder" in out["error"] and "b3-defualt" in out["error"], out


def test_a_missing_folder_without_a_slash_is_named_not_read_as_an_id() -> None:
    rc, out = compare(None, "b3-defualt", str(PROBES / "b3-replay-pretrain"))
    assert rc != 0 and "no such export folder" in out["error"] and "b3-defualt" in out["error"], out


def test_an_empty_reference_is_named() -> None:
    rc, out = compare(None, f"{PROBES / 'b3-default'},", str(PROBES / "b3-replay-pretrain"))
    assert rc != 0 and "empty experiment reference" in out["error"], out


def test_two_folders_of_one_experiment_are_refused(tmp_path: Path) -> None:
    # an older and a newer export of one study would merge into one experiment and compare it with itself
    copy = tmp_path / "b3-default-again"
    shutil.copytree(PROBES / "b3-default", copy)
    rc, out = compare(None, str(PROBES / "b3-default"), str(copy))
    assert rc != 0 and "different folders hold one experiment" in out["error"], out


def test_the_decision_names_each_condition_and_a_study_rule_can_ask_for_more(store: tuple[str, dict[str, str]]) -> None:
    url, ids = store
    rc, probe = compare(url, ids["b3-default"], ids["b3-replay-pretrain"])
    rc_strict, strict = compare(url, ids["b3-default"], ids["b3-replay-pretrain"], "--min-seeds", "6",
                                "--max-adapt-violation", "0")
    assert rc == rc_strict == 0, (probe, strict)
    assert probe["decision"]["adopt_as_candidate"] and all(probe["decision"]["checks"].values())
    checks = strict["decision"]["checks"]
    assert not strict["decision"]["adopt_as_candidate"]
    assert checks["paired seeds >= 6"] is False and checks["higher at p < 0.1"] is True
    # batch 3's H1 arm had unsafe adaptive steps, so a zero bound fails on them, and only there
    assert strict["decision"]["variant_adapt_violation_rate"] > 0
    assert checks["mean adaptive violation rate <= 0.0"] is False


def _adaptive_by_hand(arm: str, episodes: range) -> dict[int, float]:
    """Per seed: mean of return / oracle return over the window's adaptive episodes where the oracle reached 100."""
    folder = PROBES / arm
    finished = {j["id"] for j in json.loads((folder / "jobs.json").read_text()) if j["status"] == "finished"}
    ret: dict[tuple[str, int, int], float] = {}
    with (folder / "metrics.csv").open() as f:
        for r in csv.DictReader(f):
            if r["name"] == "return" and r["phase"] == "adapt" and r["job_id"] in finished:
                ret[(r["method"], int(r["seed"]), int(r["episode"]))] = float(r["value"])
    ratios: dict[int, list[float]] = {}
    for (m, seed, ep), v in ret.items():
        oracle = ret.get(("oracle", seed, ep))
        if m == "casrl" and ep in episodes and oracle is not None and oracle >= 100.0:
            ratios.setdefault(seed, []).append(v / oracle)
    return {s: sum(x) / len(x) for s, x in ratios.items()}


def test_windows_are_the_adaptive_episodes_read_by_hand_and_outside_the_decision(
        store: tuple[str, dict[str, str]]) -> None:
    url, ids = store
    rc, plain = compare(url, ids["b3-default"], ids["b3-replay-pretrain"])
    rcw, out = compare(url, ids["b3-default"], ids["b3-replay-pretrain"], "--windows", "1-3", "4-6")
    assert rc == rcw == 0, (plain, out)
    assert out["decision"] == plain["decision"] and "windows" not in plain
    for name, episodes in (("1-3", range(0, 3)), ("4-6", range(3, 6))):
        w = out["windows"][name]
        for side, arm in (("variant_by_seed", "b3-replay-pretrain"), ("base_by_seed", "b3-default")):
            got = {int(k): v for k, v in w[side].items() if v is not None}
            hand = _adaptive_by_hand(arm, episodes)
            assert hand and got.keys() == hand.keys(), (name, side, got, hand)
            assert all(abs(got[s] - hand[s]) < 1e-9 for s in hand), (name, side, got, hand)
        pairs = [w["variant_by_seed"][k] - w["base_by_seed"][k] for k in w["variant_by_seed"]
                 if w["variant_by_seed"][k] is not None and w["base_by_seed"].get(k) is not None]
        assert w["n"] == len(pairs) and abs(w["difference"] - sum(pairs) / len(pairs)) < 1e-12


def test_a_bad_window_is_named(store: tuple[str, dict[str, str]]) -> None:
    url, ids = store
    rc, out = compare(url, ids["b3-default"], ids["b3-replay-pretrain"], "--windows", "7-3")
    assert rc != 0 and "window '7-3'" in out["error"], out
