"""Checkpoints carry tensors and plain data only, verified on load; a bad newest one is set aside.

Checkpoints travel between machines (exports, imports) and are read by the workers, so
a checkpoint must not be able to run code when it is loaded, and one torn by a SIGKILL
or damaged on disk must not fail a run that has an intact older checkpoint.  Each test
here once failed: a pickle's ``__reduce__`` ran on load, a truncated newest checkpoint
failed the run on every retry, 64 flipped bytes loaded without a word, and a save that
hit a full disk left its partial temporary file behind.
"""

from __future__ import annotations

import io
import logging
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from casrl import RunSpec, run
from casrl.checkpoint import (
    HEADER_BYTES,
    MAGIC,
    CorruptCheckpoint,
    DirectoryCheckpointStore,
    MemoryCheckpointStore,
    decode_state,
    encode_state,
    seal,
    unseal,
)
from casrl.sinks import ListSink
from resume_helpers import assert_same_numbers

ROOT = Path(__file__).resolve().parents[1]
TINY = {"env.episode_steps": 12, "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 2}, "adapt_episodes": 2}


def _spec() -> RunSpec:
    return RunSpec(env="cartpole", method="casrl", seed=3, preset="smoke", overrides=TINY)


@pytest.fixture(scope="module")
def full_run() -> tuple[list[dict[str, Any]], MemoryCheckpointStore]:
    """The uninterrupted run every resume is compared with, and its checkpoints (1..9)."""
    sink, store = ListSink(), MemoryCheckpointStore()
    run(_spec(), sink, store)
    return sink.records, store


class _Shell:
    """What an attacker pickles: unpickling it runs a shell command that creates ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return os.system, (f"touch {self.marker}",)


def _malicious(form: str, marker: Path) -> bytes:
    state = {"fingerprint": "x", "done": 5, "method": {"h": _Shell(marker)}, "torch_rng": torch.zeros(4, dtype=torch.uint8)}
    if form == "raw pickle":
        return pickle.dumps(state, protocol=2)  # torch's own protocol: the unpickler reaches the GLOBAL
    buf = io.BytesIO()
    torch.save(state, buf)
    # "sealed": the header is only a checksum, anyone can compute it; weights_only still refuses
    return seal(buf.getvalue()) if form == "sealed" else buf.getvalue()


def _store_with(tmp_path: Path, full_run: Any, newest: bytes) -> DirectoryCheckpointStore:
    """A run directory as a crash leaves it: an intact checkpoint at 4 and ``newest`` at 5."""
    store = DirectoryCheckpointStore(tmp_path / "ckpt")
    (store.dir / "ckpt-000004.pt").write_bytes(full_run[1].blobs[4])
    (store.dir / "ckpt-000005.pt").write_bytes(newest)
    return store


@pytest.mark.parametrize("form", ["raw pickle", "torch.save", "sealed"])
def test_a_checkpoint_that_carries_code_is_refused_and_never_run(
    form: str, full_run: Any, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    marker = tmp_path / "pwned"
    blob = _malicious(form, marker)
    store = _store_with(tmp_path, full_run, blob)
    sink = ListSink()
    with caplog.at_level(logging.WARNING, logger="casrl.checkpoint"):
        summary = run(_spec(), sink, store)
    assert not marker.exists()  # the __reduce__ never ran
    assert summary["resumed_from"] == 4  # the previous checkpoint was used instead
    assert_same_numbers(sink.records, full_run[0][4:])
    assert (store.dir / "ckpt-000005.pt.corrupt").read_bytes() == blob  # kept, renamed
    assert "checkpoint ckpt-000005.pt refused: it holds objects other than tensors and plain data" in caplog.text


def test_a_store_that_cannot_set_aside_refuses_with_a_message_naming_the_checkpoint(tmp_path: Path) -> None:
    class BytesOnly:  # the CheckpointStore protocol only: save and latest
        def save(self, episode: int, blob: bytes) -> None:
            raise AssertionError("no episode may run on a refused checkpoint")

        def latest(self) -> tuple[int, bytes]:
            return 7, _malicious("torch.save", marker)

    marker = tmp_path / "pwned"
    with pytest.raises(CorruptCheckpoint, match=r"checkpoint ckpt-000007\.pt refused: it holds objects other than tensors"):
        run(_spec(), ListSink(), BytesOnly())
    assert not marker.exists()


def test_a_truncated_newest_checkpoint_is_set_aside_and_the_run_resumes_bit_identically(full_run: Any, tmp_path: Path) -> None:
    blob = full_run[1].blobs[5]
    torn = blob[: len(blob) // 2]  # what a SIGKILL during a non-atomic copy leaves
    store = _store_with(tmp_path, full_run, torn)
    sink = ListSink()
    summary = run(_spec(), sink, store)
    assert summary["resumed_from"] == 4
    assert_same_numbers(sink.records, full_run[0][4:])  # every number as in the uninterrupted run
    assert (store.dir / "ckpt-000005.pt.corrupt").read_bytes() == torn
    assert store.latest()[0] == len(full_run[0]) == 9 and summary["episodes"] == 9  # it finished 9 of 9 episodes


def test_flipped_bytes_are_caught_by_the_checksum(full_run: Any, tmp_path: Path) -> None:
    blob = bytearray(full_run[1].blobs[5])
    middle = len(blob) // 2
    blob[middle : middle + 64] = bytes(b ^ 0xFF for b in blob[middle : middle + 64])
    with pytest.raises(CorruptCheckpoint, match="SHA-256 does not match"):
        decode_state(bytes(blob), "ckpt-000005.pt")
    store = _store_with(tmp_path, full_run, bytes(blob))
    sink = ListSink()
    assert run(_spec(), sink, store)["resumed_from"] == 4
    assert_same_numbers(sink.records, full_run[0][4:])
    assert (store.dir / "ckpt-000005.pt.corrupt").exists()


def test_a_checkpoint_without_the_header_is_read_only_under_weights_only(full_run: Any, tmp_path: Path) -> None:
    """The documented decision for checkpoints written before the header: tensors and plain data still load."""
    sealed = full_run[1].blobs[5]
    assert sealed.startswith(MAGIC)
    legacy = unseal(sealed, "ckpt-000005.pt")  # exactly what the old format wrote: torch.save(state)
    assert legacy == sealed[HEADER_BYTES:]
    store = _store_with(tmp_path, full_run, legacy)
    sink = ListSink()
    assert run(_spec(), sink, store)["resumed_from"] == 5
    assert_same_numbers(sink.records, full_run[0][5:])
    assert not list(store.dir.glob("*.corrupt"))


def test_numpy_state_becomes_tensors_at_save_time_and_comes_back_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    state = {
        "a": rng.normal(size=(3, 4)),
        "i": np.arange(5, dtype=np.int16),
        "b": np.array([True, False]),
        "s": np.float32(1.5),
        "rng": rng.bit_generator.state,  # a plain dict with 128-bit ints
        "nested": [({"x": np.uint8(7)},)],
    }
    back = decode_state(encode_state(state), "ckpt-000001.pt")
    assert back["a"].dtype == np.float64 and np.array_equal(back["a"], state["a"])
    assert back["i"].dtype == np.int16 and back["b"].dtype == np.bool_
    assert isinstance(back["s"], np.float32) and back["s"] == np.float32(1.5)
    assert back["rng"] == state["rng"] and back["nested"][0][0]["x"] == 7
    with pytest.raises(TypeError, match=r"state\.method\.opt: a builtins\.object is not tensors or plain data"):
        encode_state({"method": {"opt": object()}})


def test_a_failed_save_leaves_no_temporary_file(full_run: Any, tmp_path: Path) -> None:
    """A real write failure: a process whose file size limit the checkpoint exceeds (as on a full disk)."""
    directory = tmp_path / "ckpt"
    blob_path = tmp_path / "blob"
    blob_path.write_bytes(full_run[1].blobs[9])
    script = textwrap.dedent(
        f"""
        import resource, signal, sys
        from pathlib import Path
        from casrl.checkpoint import DirectoryCheckpointStore
        store = DirectoryCheckpointStore({str(directory)!r})
        blob = Path({str(blob_path)!r}).read_bytes()
        store.save(1, blob[:1000])
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, resource.RLIM_INFINITY))
        try:
            store.save(2, blob)
        except OSError as exc:
            print("save failed:", exc.strerror)
            sys.exit(3)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "File too large" in proc.stdout
    assert sorted(p.name for p in directory.iterdir()) == ["ckpt-000001.pt"]  # no partial .tmp left
