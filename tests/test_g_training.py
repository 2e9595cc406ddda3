"""``bench/g_training.py``: g trained further from a run's checkpoint, scored on fresh oracle episodes.

Whether g's update budget binds is read from this tool, so what it must show is checked on a real
(tiny) trained run: h alone does not move while g trains (only g's weights take the updates), g's
error does move, and the same command gives the same numbers.
"""

from __future__ import annotations

from pathlib import Path

from bench_helpers import bench_json, run_bench


def further(run_dir: Path, *extra: str) -> dict:
    return bench_json("g_training.py", str(run_dir), "--cells", "l=0.6,p_m=0.2,c_m=0.6", "--extra", "0", "30", "60",
                      "--seed", "5", *extra)


def test_only_g_moves_and_the_same_command_gives_the_same_numbers(run_dir: Path) -> None:
    out = further(run_dir)
    (cell,) = out["cells"]
    rows = [out["mse"][k][cell]["all"] for k in ("0", "30", "60")]
    assert rows[0]["n"] > 0 and all(r["n"] == rows[0]["n"] for r in rows)
    assert rows[0]["h"] == rows[1]["h"] == rows[2]["h"]  # h takes none of g's updates
    assert len({r["h+g"] for r in rows}) == 3  # g does
    assert further(run_dir)["mse"] == out["mse"]


def test_the_extra_counts_must_increase(run_dir: Path) -> None:
    proc = run_bench("g_training.py", str(run_dir), "--extra", "50", "10")
    assert proc.returncode != 0 and "increasing" in proc.stderr


def test_a_set_option_trains_the_same_checkpoint_another_way(run_dir: Path) -> None:
    """--set lays an override over the run's: the same state before g trains, other numbers after."""
    plain = further(run_dir)
    other = further(run_dir, "--set", "anp.residual_targets=true")
    (cell,) = plain["cells"]
    assert other["sets"] == {"anp.residual_targets": True} and plain["sets"] == {}
    assert other["mse"]["0"] == plain["mse"]["0"]  # one checkpoint, untouched until g trains
    assert other["mse"]["60"][cell]["all"]["h"] == plain["mse"]["60"][cell]["all"]["h"]
    assert other["mse"]["60"][cell]["all"]["h+g"] != plain["mse"]["60"][cell]["all"]["h+g"]


def test_a_set_key_that_does_not_exist_is_named(run_dir: Path) -> None:
    proc = run_bench("g_training.py", str(run_dir), "--extra", "0", "--set", "anp.no_such_option=1")
    assert proc.returncode != 0 and "no_such_option" in proc.stderr
