"""``bench/constraint_audit.py`` on a real (tiny) trained run: the counts at several risk levels.

The mechanism findings of docs/probes.md are read from this tool, so its ``--delta`` counts are
checked for what they must be by construction: the same candidates and the same truth at every
delta, flags that only fall as delta rises (a candidate flagged at a higher delta has more than
that share of unsafe particles, so it is flagged at every lower one too), and the run's own
delta reported as before; and the truly safe candidates' true margins to the bounds are never negative.
The truth itself (``true_unsafe``: flag and margin, in degrees) is checked against cases whose answer
is known by hand and against the environment's own stepping.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from bench_helpers import bench_json
from casrl.registry import make_env

ROOT = Path(__file__).resolve().parents[1]


def audit(run_dir: Path, *extra: str) -> dict:
    return bench_json("constraint_audit.py", str(run_dir), "--drive", "oracle", "--every", "3", "--candidates", "60",
                      "--seed", "5", "--params", "l=0.6,p_m=0.2,c_m=0.6", *extra)


def test_flags_fall_as_delta_rises_over_the_same_candidates(run_dir: Path) -> None:
    plain = audit(run_dir)
    out = audit(run_dir, "--delta", "0.2", "0.4", "0.8")
    assert out["audit"] == plain["audit"]  # the run's own delta (0 in the smoke preset), counted as before
    assert out["model_error"] == plain["model_error"]
    levels = [out["audit"]] + [out["audit_at_delta"][d] for d in ("0.2", "0.4", "0.8")]
    assert plain["audit_at_delta"] == {}
    medians = [x for v in out["margin_median_deg"].values() for x in v.values() if x is not None]
    assert medians and all(x >= 0 for x in medians)  # every truly safe candidate stays inside the bounds
    for key, base in out["audit"].items():
        rows = [level[key] for level in levels]
        assert all(r["truly_safe"] == base["truly_safe"] and r["truly_unsafe"] == base["truly_unsafe"] for r in rows)
        for name in ("false_alarms", "detections"):
            counts = [r[name] for r in rows]
            assert counts == sorted(counts, reverse=True), (key, name, counts)
    total = lambda level, name: sum(v[name] for v in level.values())  # noqa: E731
    assert total(out["audit"], "false_alarms") + total(out["audit"], "detections") > 0  # something was flagged at 0
    flagged = lambda level: total(level, "false_alarms") + total(level, "detections")  # noqa: E731
    assert flagged(out["audit"]) > flagged(out["audit_at_delta"]["0.8"])  # some flags were one particle's, not all


def _audit_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("constraint_audit", ROOT / "bench" / "constraint_audit.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


NOMINAL = {"l": 0.6, "p_m": 0.6, "c_m": 0.6}


def test_the_truth_and_its_margin_where_the_answer_is_known() -> None:
    true_unsafe = _audit_module().true_unsafe
    hanging = np.array([0.0, 0.0, np.pi, 0.0])  # at rest, hanging: an equilibrium without force
    unsafe, margin = true_unsafe(hanging, np.zeros((1, 20, 1)), NOMINAL, 10.0, 10)
    assert not unsafe[0] and margin[0] == pytest.approx(45.0, abs=1e-9)  # 225 deg - 180 deg, in degrees
    spinning = np.array([0.0, 0.0, np.pi, 10.0])  # swung hard past 225 deg
    unsafe, margin = true_unsafe(spinning, np.zeros((1, 20, 1)), NOMINAL, 10.0, 10)
    assert unsafe[0] and margin[0] < 0


def test_the_truth_is_the_environments() -> None:
    # candidates from near upright, falling: some leave the safe set past -10 deg, some are caught
    true_unsafe = _audit_module().true_unsafe
    start = np.array([0.0, 0.0, 0.05, -1.0])
    seqs = np.random.default_rng(0).uniform(-1.0, 1.0, size=(60, 10, 1))
    unsafe, margin = true_unsafe(start, seqs, NOMINAL, 10.0, 10)
    env = make_env("cartpole", 200)
    by_env = []
    for seq in seqs:
        env.reset(seed=0, options={"params": NOMINAL, "state": start.tolist()})
        by_env.append(any(env.step(a.astype(np.float32))[4]["unsafe"] for a in seq))
    clear = np.abs(margin) > 0.05  # the environment judges its float32 observation: leave the bound's edge out
    assert 0 < unsafe[clear].sum() < clear.sum()  # both kinds are there, so agreement is not one-sided
    assert (unsafe[clear] == np.array(by_env)[clear]).all()
