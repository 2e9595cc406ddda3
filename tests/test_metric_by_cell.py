"""``bench/metric_by_cell.py`` and ``bench/episode_agreement.py`` on committed probe exports: the numbers the batches quote.

Each seed weighs the same: the line's mean is the mean of the per-seed means, which this
test recomputes from ``metrics.csv`` itself.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXPORT = ROOT / "docs" / "data" / "probes" / "b8-evidence-gate"


def _lines(*args: str) -> list[str]:
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "metric_by_cell.py"), str(EXPORT), *args],
                         check=True, capture_output=True, text=True).stdout
    return [ln for ln in out.splitlines() if not ln.startswith("#")]


def test_the_mean_is_over_seeds_and_each_cell_apart() -> None:
    lines = _lines("evidence_w", "--method", "casrl", "--phase", "eval")
    by_cell = {ln.split()[4]: ln for ln in lines}
    assert sorted(by_cell) == ["0-0-0", "0-1-0", "0-2-0"]  # the probe's three cells, and no other phase
    with open(EXPORT / "metrics.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["name"] == "evidence_w" and r["phase"] == "eval" and r["cell"] == "0-0-0"]
    per_seed: dict[int, list[float]] = {}
    for r in rows:
        per_seed.setdefault(int(r["seed"]), []).append(float(r["value"]))
    expected = sum(sum(v) / len(v) for v in per_seed.values()) / len(per_seed)
    fields = by_cell["0-0-0"].split()
    assert abs(float(fields[5]) - expected) < 1e-3 * max(1.0, abs(expected)) and fields[6] == f"(n={len(per_seed)})"
    # the gate is shut at the nominal cell and open elsewhere: what batch 8 reports
    assert float(by_cell["0-1-0"].split()[5]) < 0.05 < float(by_cell["0-0-0"].split()[5])


def test_a_metric_that_the_export_lacks_says_so() -> None:
    assert _lines("no_such_metric") == ["no_such_metric: no finite values"]


def test_episode_agreement_reads_each_episode_against_the_oracles_same_episode() -> None:
    """Batch 12's H1 arm, 3 episodes per cell: seed 28 fails all three at the light pole, seed 29 wins one."""
    export = ROOT / "docs" / "data" / "probes" / "b12-replay-pretrain"
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "episode_agreement.py"), str(export)],
                         check=True, capture_output=True, text=True).stdout.splitlines()
    assert "cell 0-0-0 seed 28: 0.01 0.01 0.01  0/3 succeed  (agree)" in out
    assert any(ln.startswith("cell 0-0-0 seed 29: ") and ln.endswith("1/3 succeed") for ln in out)
    summary = json.loads(out[-1])["cells"]
    assert set(summary) == {"0-0-0", "0-1-0"}  # p_m = 1.0 is infeasible: the oracle is below 100 there
    assert summary["0-0-0"]["episodes"] == 15 and summary["0-0-0"]["seeds"] == 5
