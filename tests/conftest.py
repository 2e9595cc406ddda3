import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _one_thread():
    import torch

    torch.set_num_threads(1)
    yield


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny trained CASRL run laid out as ``casrl train --out`` writes it: what the checkpoint tools in
    ``bench/`` (the constraint audit, g's further training) read."""
    out = tmp_path_factory.mktemp("audit") / "run"
    args = [sys.executable, "-m", "casrl.cli", "train", "--env", "cartpole", "--method", "casrl", "--seed", "3",
            "--episodes", "2", "--out", str(out), "--preset", "smoke",
            "--set", "env.episode_steps=40", "--set", "eval.grid_size=1", "--set", "pretrain.mpc_episodes=0"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr
    return out
