"""Checkpoints: the file format, and the stores the run loop saves the whole run state to.

A store only moves bytes; what goes in the blob is decided here and in the run loop.  Saves
are atomic (write to a temporary name, then rename), so a crash mid-save leaves the
previous checkpoint intact, and a failed save removes its temporary file, so a full disk
is not kept full by the attempts to write to it.

The format.  A checkpoint is ``MAGIC`` + the payload's length (8 bytes, big-endian) + the
SHA-256 of the payload (32 bytes) + the payload, in the one atomically written file.  The
payload is ``torch.save`` of tensors and plain data only (dicts, lists, tuples, strings,
numbers, booleans, None); numpy arrays and scalars are turned into tagged tensors at save
time (:func:`to_plain`) and back at load time (:func:`from_plain`).  It is read with
``torch.load(weights_only=True)``, whose unpickler refuses every class outside torch's
small allow-list, so a checkpoint cannot carry code: a checkpoint arrives from other
machines (``casrl import``, an uploaded export) and is unpickled by the workers.  The
checksum catches what ``weights_only`` cannot: a file torn by a crash or flipped bytes,
which would otherwise load and fail later as NaNs.

A checkpoint written before the header existed (no ``MAGIC``) is read only if it loads
under ``weights_only=True``; it has no checksum to verify.

A bad checkpoint (:class:`CorruptCheckpoint`) is set aside by a store that can
(:class:`SetsAside`): kept under ``ckpt-000012.pt.corrupt`` for a person to look at, and
no longer a candidate, so :func:`load_latest` resumes from the next newest one instead of
failing the run for good.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import pickle
import re
import struct
import tempfile
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

log = logging.getLogger(__name__)

#: a checkpoint's file name, ``ckpt-000012.pt`` (the episode count it resumes at); every store uses it
CHECKPOINT_NAME = re.compile(r"^ckpt-(\d{6,})\.pt$")
#: what a set-aside checkpoint's name ends with (it no longer matches ``CHECKPOINT_NAME``)
CORRUPT_SUFFIX = ".corrupt"
#: the first bytes of every checkpoint this library writes
MAGIC = b"CASRL-CKPT1\n"
_HEADER = struct.Struct(">Q32s")  # payload length, SHA-256 of the payload
HEADER_BYTES = len(MAGIC) + _HEADER.size
#: the key that marks a numpy value turned into a tensor by ``to_plain``
_NUMPY_TAG = "__casrl_numpy__"
_PLAIN = (str, int, float, bool, bytes, type(None))


def checkpoint_file(episode: int) -> str:
    return f"ckpt-{int(episode):06d}.pt"


class CorruptCheckpoint(ValueError):
    """A checkpoint that is torn, altered, or holds more than tensors and plain data."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"checkpoint {name} refused: {reason}")
        self.name = name
        self.reason = reason


# ----------------------------------------------------------------------------- the format
def seal(payload: bytes) -> bytes:
    """``payload`` with the header (magic, length, SHA-256) in front: one blob, one atomic file."""
    return MAGIC + _HEADER.pack(len(payload), hashlib.sha256(payload).digest()) + payload


def unseal(blob: bytes, name: str) -> bytes:
    """The payload of a sealed checkpoint, verified; a blob without the header is returned as is (legacy)."""
    if not blob.startswith(MAGIC):
        if MAGIC.startswith(blob[: len(MAGIC)]) and len(blob) < HEADER_BYTES:
            raise CorruptCheckpoint(name, f"truncated inside its header ({len(blob)} bytes)")
        return blob
    if len(blob) < HEADER_BYTES:
        raise CorruptCheckpoint(name, f"truncated inside its header ({len(blob)} bytes)")
    length, digest = _HEADER.unpack_from(blob, len(MAGIC))
    payload = blob[HEADER_BYTES:]
    if len(payload) != length:
        raise CorruptCheckpoint(name, f"truncated or extended: {len(payload)} payload bytes, the header says {length}")
    if hashlib.sha256(payload).digest() != digest:
        raise CorruptCheckpoint(name, "its SHA-256 does not match the header (altered or damaged bytes)")
    return payload


def to_plain(value: Any, path: str = "state") -> Any:
    """``value`` as tensors and plain data only, the objects ``torch.load(weights_only=True)`` reads.

    numpy arrays and scalars become tagged tensors (bit for bit, :func:`from_plain` restores
    them); anything else that is not a tensor or plain data is refused here, at save time,
    naming where it is, so a checkpoint that could not be read back is never written.
    Containers that need no change are returned as they are (a module's ``state_dict`` keeps
    its ``_metadata``).
    """
    if isinstance(value, torch.Tensor) or isinstance(value, _PLAIN):
        return value
    if isinstance(value, (torch.dtype, torch.device, torch.Size)):
        return value
    if isinstance(value, (np.ndarray, np.generic)):
        array = np.asarray(value)
        if array.dtype.hasobject or array.dtype.fields is not None or array.dtype.kind in "USVMm":
            raise TypeError(f"{path}: a numpy array of dtype {array.dtype} is not tensors or plain data")
        return {_NUMPY_TAG: torch.from_numpy(np.array(array, copy=True, order="C")), "scalar": isinstance(value, np.generic)}
    if isinstance(value, Mapping):
        if type(value) not in (dict, OrderedDict):
            raise TypeError(f"{path}: a {type(value).__name__} is not tensors or plain data (use a dict)")
        items = {}
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{path}: a key of type {type(k).__name__} is not plain data")
            items[k] = to_plain(v, f"{path}.{k}")
        if all(items[k] is value[k] for k in value):
            return value
        out = type(value)(items)
        if hasattr(value, "_metadata"):
            out._metadata = value._metadata  # type: ignore[attr-defined]
        return out
    if isinstance(value, (list, tuple)):
        if isinstance(value, tuple) and type(value) is not tuple:
            raise TypeError(f"{path}: a {type(value).__name__} is not tensors or plain data")
        converted = [to_plain(v, f"{path}[{i}]") for i, v in enumerate(value)]
        if all(a is b for a, b in zip(converted, value)):
            return value
        return type(value)(converted)
    raise TypeError(f"{path}: a {type(value).__module__}.{type(value).__name__} is not tensors or plain data")


def from_plain(value: Any) -> Any:
    """The inverse of :func:`to_plain`: tagged tensors back to numpy arrays and scalars."""
    if isinstance(value, dict):
        if _NUMPY_TAG in value and isinstance(value[_NUMPY_TAG], torch.Tensor):
            array = value[_NUMPY_TAG].numpy()
            return array[()] if value.get("scalar") else array
        changed = {k: from_plain(v) for k, v in value.items()}
        if all(changed[k] is value[k] for k in value):
            return value
        out = type(value)(changed)
        if hasattr(value, "_metadata"):
            out._metadata = value._metadata  # type: ignore[attr-defined]
        return out
    if isinstance(value, (list, tuple)):
        converted = [from_plain(v) for v in value]
        if all(a is b for a, b in zip(converted, value)):
            return value
        return type(value)(converted)
    return value


def encode_state(state: dict[str, Any]) -> bytes:
    """A run state as a sealed checkpoint blob; raises TypeError for anything but tensors and plain data."""
    buf = io.BytesIO()
    torch.save(to_plain(state), buf)
    return seal(buf.getvalue())


def _torch_reason(exc: BaseException) -> str:
    """The informative part of torch's message (it wraps the reason in advice to load unsafely)."""
    parts = [p.strip() for p in re.split(r"\n\s*\n", str(exc)) if p.strip()]
    boilerplate = ("Weights only load failed", "Check the documentation", "Please file an issue")
    kept = [p for p in parts if not p.startswith(boilerplate)]
    text = " ".join(kept) if kept else (parts[0] if parts else type(exc).__name__)
    return " ".join(text.split())[:300]


def decode_state(blob: bytes, name: str, map_location: Any = None) -> dict[str, Any]:
    """A checkpoint blob back to the run state: header verified, then ``torch.load(weights_only=True)``.

    Raises :class:`CorruptCheckpoint` naming ``name`` for a torn or altered blob, one that
    holds any object outside torch's allow-list (nothing in it is ever executed), and one
    that is not a run state.
    """
    payload = unseal(blob, name)
    legacy = not blob.startswith(MAGIC)
    try:
        state = torch.load(io.BytesIO(payload), weights_only=True, map_location=map_location)
    except pickle.UnpicklingError as exc:
        raise CorruptCheckpoint(
            name, f"it holds objects other than tensors and plain data, which are never unpickled ({_torch_reason(exc)})"
        ) from exc
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError, EOFError, ValueError... for a torn file
        kind = "unreadable, and it has no checksum header" if legacy else "unreadable"
        raise CorruptCheckpoint(name, f"{kind} ({type(exc).__name__}: {_torch_reason(exc)})") from exc
    if not isinstance(state, dict):
        raise CorruptCheckpoint(name, f"it holds a {type(state).__name__}, not a run state")
    return from_plain(state)


# ----------------------------------------------------------------------------- stores
@runtime_checkable
class CheckpointStore(Protocol):
    def save(self, episode: int, blob: bytes) -> None: ...

    def latest(self) -> tuple[int, bytes] | None: ...


@runtime_checkable
class SetsAside(Protocol):
    """A store that can take a bad checkpoint out of ``latest()``'s candidates, keeping its bytes."""

    def set_aside(self, episode: int, reason: str) -> object: ...


def load_latest(store: CheckpointStore, map_location: Any = None) -> tuple[int, dict[str, Any]] | None:
    """The newest checkpoint of ``store`` that verifies, decoded: ``(episode, state)``, or None.

    A bad one is set aside (when the store can) and the next newest is tried, so a
    checkpoint torn by a SIGKILL costs the episodes since the previous one instead of the
    job.  A store that cannot set aside raises the :class:`CorruptCheckpoint`.
    """
    seen: set[int] = set()
    while (latest := store.latest()) is not None:
        episode, blob = latest
        name = checkpoint_file(episode)
        try:
            return episode, decode_state(blob, name, map_location)
        except CorruptCheckpoint as exc:
            if not isinstance(store, SetsAside) or episode in seen:
                raise
            seen.add(episode)
            log.warning("%s; setting it aside and trying the previous checkpoint", exc)
            store.set_aside(episode, exc.reason)
    return None


def _write_atomically(directory: Path, name: str, blob: bytes) -> None:
    """``directory/name`` via a temporary file and a rename; the temporary file never outlives a failure."""
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".ckpt-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(blob)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, directory / name)
    finally:
        if os.path.exists(tmp):  # the write or the rename failed (a full disk, a quota)
            os.unlink(tmp)


def aside_name(exists: Any, name: str) -> str:
    """``name.corrupt``, or ``name.corrupt-2``... when an earlier one was set aside under that name."""
    target, n = name + CORRUPT_SUFFIX, 1
    while exists(target):
        n += 1
        target = f"{name}{CORRUPT_SUFFIX}-{n}"
    return target


class MemoryCheckpointStore:
    """Keeps every checkpoint in memory; tests resume from any of them."""

    def __init__(self) -> None:
        self.blobs: dict[int, bytes] = {}
        self.set_aside_blobs: dict[int, tuple[bytes, str]] = {}

    def save(self, episode: int, blob: bytes) -> None:
        self.blobs[episode] = blob

    def latest(self) -> tuple[int, bytes] | None:
        if not self.blobs:
            return None
        ep = max(self.blobs)
        return ep, self.blobs[ep]

    def set_aside(self, episode: int, reason: str) -> None:
        self.set_aside_blobs[episode] = (self.blobs.pop(episode), reason)


class DirectoryCheckpointStore:
    """``DIR/ckpt-000012.pt`` files; keeps the newest ``keep`` of them (and every set-aside one)."""

    def __init__(self, directory: str | Path, keep: int = 2) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.keep = keep

    def _existing(self) -> list[tuple[int, Path]]:
        found = []
        for p in self.dir.iterdir():
            m = CHECKPOINT_NAME.match(p.name)
            if m:
                found.append((int(m.group(1)), p))
        return sorted(found)

    def save(self, episode: int, blob: bytes) -> None:
        _write_atomically(self.dir, checkpoint_file(episode), blob)
        for _, old in self._existing()[: -self.keep]:
            old.unlink(missing_ok=True)

    def latest(self) -> tuple[int, bytes] | None:
        existing = self._existing()
        if not existing:
            return None
        ep, path = existing[-1]
        return ep, path.read_bytes()

    def set_aside(self, episode: int, reason: str) -> None:
        name = checkpoint_file(episode)
        target = aside_name(lambda n: (self.dir / n).exists(), name)
        os.replace(self.dir / name, self.dir / target)
        log.warning("checkpoint %s set aside as %s: %s", self.dir / name, target, reason)
