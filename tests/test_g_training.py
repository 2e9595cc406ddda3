"""``bench/g_training.py``: g trained further from a run's checkpoint, scored on fresh oracle episodes.

Whether g's update budget binds is read from this tool, so what it must show is checked on a real
(tiny) trained run: h alone does not move while g trains (only g's weights take the updates), g's
error does move, and the same command gives the same numbers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def further(run_dir: Path, *extra: str) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "g_training.py"), str(run_dir),
                           "--cells", "l=0.6,p_m=0.2,c_m=0.6", "--extra", "0", "30", "60", "--seed", "5", *extra],
                          capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_only_g_moves_and_the_same_command_gives_the_same_numbers(run_dir: Path) -> None:
    out = further(run_dir)
    (cell,) = out["cells"]
    rows = [out["mse"][k][cell]["all"] for k in ("0", "30", "60")]
    assert rows[0]["n"] > 0 and all(r["n"] == rows[0]["n"] for r in rows)
    assert rows[0]["h"] == rows[1]["h"] == rows[2]["h"]  # h takes none of g's updates
    assert len({r["h+g"] for r in rows}) == 3  # g does
    assert further(run_dir)["mse"] == out["mse"]


def test_the_extra_counts_must_increase(run_dir: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "g_training.py"), str(run_dir), "--extra", "50", "10"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert proc.returncode != 0 and "increasing" in proc.stderr
