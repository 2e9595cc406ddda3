"""Pre-training done once per seed and reused by every run that would repeat it.

Method science compares variants at the same seeds.  Every CASRL variant and PETS at a
seed pre-train h on the same T_pre episodes with the same data, planner and settings, so
their pre-training phases compute the same numbers; a variant that differs only after
pre-training (in g, the planner's constraints, what is learned in T_adapt) need not pay
for that phase again.

What is cached is the state every such method shares at the end of its last T_pre
episode, *before* ``end_phase("pretrain")`` (where CASRL trains g_0: that stays the
method's own): h, its optimiser, the T_pre replay, the planner's warm start, the
counters and the method's random generators, plus the pre-training episodes' records.
A run that finds its entry loads that state, writes those records to its sink (their
timing metrics set to 0: the compute was spent by the run that made the entry) and goes
on with ``end_phase``; its numbers are those of a run that pre-trained itself (tests).

The key (:func:`pretrain_key`) is a hash of everything that decides pre-training: the
environment and its settings, the seed, the pre-training, ensemble, CEM and planner
settings (less those that only matter once a prior rollout runs), the planner's row
layout and the device kind.  A method opts in through ``pretrain_signature``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from casrl.checkpoint import CorruptCheckpoint, decode_state, encode_state

#: bump when what a cache entry holds changes: old entries then miss instead of misleading
CACHE_VERSION = 1
#: the planner settings that do not enter pre-training: its MPC episodes plan without a prior
#: rollout (so no prior constraint), and with an untrained g there is no context to size
PLANNER_FIELDS_UNUSED_IN_PRETRAINING = ("prior_constraint", "prior_constraint_until", "prior_propagation", "context_size")
#: the ensemble settings that only act after pre-training (h refitted in the adaptive phase)
ENSEMBLE_FIELDS_UNUSED_IN_PRETRAINING = ("refit_in_adapt",)


@runtime_checkable
class PretrainCache(Protocol):
    """Bytes by key; an entry is written once and never changed."""

    def get(self, key: str) -> bytes | None: ...

    def put(self, key: str, blob: bytes) -> None: ...


class MemoryPretrainCache:
    def __init__(self) -> None:
        self.blobs: dict[str, bytes] = {}

    def get(self, key: str) -> bytes | None:
        return self.blobs.get(key)

    def put(self, key: str, blob: bytes) -> None:
        self.blobs.setdefault(key, blob)


class DirectoryPretrainCache:
    """``DIR/<key>.pt``, written atomically (a torn entry never appears under its name)."""

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        if not key.isalnum():
            raise ValueError(f"a pre-training cache key is a hex digest, got {key!r}")
        return self.dir / f"{key}.pt"

    def get(self, key: str) -> bytes | None:
        path = self._path(key)
        return path.read_bytes() if path.exists() else None

    def put(self, key: str, blob: bytes) -> None:
        path = self._path(key)
        if path.exists():
            return
        fd, tmp = tempfile.mkstemp(dir=self.dir, prefix=".pre-", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(blob)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


def pretrain_key(env: str, seed: int, signature: dict[str, Any]) -> str:
    """The cache key of one seed's pre-training: a SHA-256 of what decides it."""
    body = json.dumps({"version": CACHE_VERSION, "env": env, "seed": int(seed), **signature}, sort_keys=True, default=str)
    return hashlib.sha256(body.encode()).hexdigest()


def encode_entry(method_state: dict[str, Any], records: list[dict[str, Any]]) -> bytes:
    return encode_state({"method": method_state, "records": records})


def decode_entry(blob: bytes, key: str, map_location: Any = None) -> tuple[dict[str, Any], list[dict[str, Any]]] | None:
    """An entry's shared state and records, or None when it does not verify (it is then ignored)."""
    try:
        state = decode_state(blob, f"pretrain-cache/{key[:12]}", map_location)
    except CorruptCheckpoint:
        return None
    return state["method"], state["records"]
