"""``bench/same_records.py`` on committed exports: the free check that a longer budget repeats a shorter one.

The budget curve (100 adaptive episodes) and casrl-v2 (40) share seeds 0 and 1. Their CASRL
jobs ran on one host kind and repeat each other bit for bit up to episode 40 (590 and 594
rows, the count ``docs/results.md`` gives); casrl-v2's PETS jobs at those seeds ran on
another host kind, and differ from the first fit of h on.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "data"


def _check(*args: str) -> dict:
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "same_records.py"), str(DATA / "casrl-v2"),
                          str(DATA / "casrl-budget"), *args], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["jobs"]


def test_the_budget_curve_repeats_casrl_v2_where_one_host_kind_ran_both() -> None:
    jobs = _check("--adapt-episodes", "40")
    assert {k: (v["rows"], v["differing"]) for k, v in jobs.items() if k.startswith("casrl/")} == {
        "casrl/0": (590, 0), "casrl/1": (594, 0)}
    for seed in (0, 1):
        first = jobs[f"pets/{seed}"]["first_difference"]
        assert first["phase"] == "pretrain" and first["episode"] == 0  # another host: apart from the first fit on
    # a row one export lacks is a difference: casrl-v2 stops at 40 adaptive episodes, so asking for 45
    # cannot pass on the rows it never wrote
    more = _check("--adapt-episodes", "45", "--method", "casrl")
    assert more["casrl/0"]["rows"] > 590 and more["casrl/0"]["differing"] == more["casrl/0"]["rows"] - 590
