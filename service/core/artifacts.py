"""Artifacts (checkpoints, plots) behind one fsspec URL: a directory, or ``s3://``.

Paths are built only from server-generated identifiers (job ids are hex digests made by
the service) and fixed names; every component is checked against a strict pattern so
no user-supplied string can walk out of the artifact root.
"""

from __future__ import annotations

import logging
import os
import posixpath
import re
import uuid
from typing import Any

from fsspec.core import url_to_fs

log = logging.getLogger(__name__)

_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


class UnsafePath(ValueError):
    pass


def safe_component(part: str) -> str:
    if not isinstance(part, str) or not _SAFE.match(part) or ".." in part:
        raise UnsafePath(f"refusing artifact path component {part!r}")
    return part


class ArtifactStore:
    """Byte blobs under a root URL, written atomically (temporary name, then move)."""

    def __init__(self, url: str, **options: Any) -> None:
        self.url = url
        self.fs, root = url_to_fs(url, **options)
        self.root = root.rstrip("/")
        self._local = "file" in (self.fs.protocol if isinstance(self.fs.protocol, tuple) else (self.fs.protocol,))
        if self._local:
            self.fs.makedirs(self.root, exist_ok=True)

    def path(self, *parts: str) -> str:
        return posixpath.join(self.root, *(safe_component(p) for p in parts))

    def uri(self, *parts: str) -> str:
        """A URL a person can open (``s3://...`` or a local path)."""
        path = self.path(*parts)
        return self.fs.unstrip_protocol(path) if not self._local else path

    def put_bytes(self, parts: tuple[str, ...], data: bytes) -> str:
        final = self.path(*parts)
        parent = posixpath.dirname(final)
        if self._local:
            self.fs.makedirs(parent, exist_ok=True)
        tmp = posixpath.join(parent, f".tmp-{uuid.uuid4().hex}")
        moved = False
        try:
            with self.fs.open(tmp, "wb") as fh:
                fh.write(data)
                if self._local:
                    fh.flush()
                    os.fsync(fh.fileno())
            # local: an atomic rename; S3: a server-side copy (the object appears whole or not at all)
            self.fs.mv(tmp, final)
            moved = True
        finally:
            if not moved:  # a failed write (a full disk) must not leave its partial file to keep the disk full
                self._remove_quietly(tmp)
        return final

    def _remove_quietly(self, path: str) -> None:
        try:
            if self.fs.exists(path):
                self.fs.rm(path)
        except OSError:
            log.warning("could not remove the temporary file %s", path, exc_info=True)

    def move(self, source: tuple[str, ...], target: tuple[str, ...]) -> str:
        """Renames an artifact (local: atomic; S3: copy, then delete); returns the new path."""
        final = self.path(*target)
        self.fs.mv(self.path(*source), final)
        return final

    def get_bytes(self, parts: tuple[str, ...]) -> bytes:
        with self.fs.open(self.path(*parts), "rb") as fh:
            return fh.read()

    def exists(self, parts: tuple[str, ...]) -> bool:
        return bool(self.fs.exists(self.path(*parts)))

    def list(self, parts: tuple[str, ...]) -> list[str]:
        """Names directly under ``parts`` (empty when nothing is there)."""
        base = self.path(*parts)
        try:
            entries = self.fs.ls(base, detail=False, refresh=True)
        except FileNotFoundError:
            return []
        return sorted(posixpath.basename(str(e).rstrip("/")) for e in entries)

    def delete(self, parts: tuple[str, ...]) -> None:
        try:
            self.fs.rm(self.path(*parts))
        except FileNotFoundError:
            pass

    def check(self) -> None:
        """Raises if the store cannot be written and read back (the health check)."""
        probe = ("health", "probe")
        self.put_bytes(probe, b"ok")
        if self.get_bytes(probe) != b"ok":
            raise OSError("artifact store read back something else")


def open_store(url: str, options: dict[str, Any] | None = None) -> ArtifactStore:
    return ArtifactStore(url, **(options or {}))


__all__ = ["ArtifactStore", "UnsafePath", "open_store", "safe_component"]
