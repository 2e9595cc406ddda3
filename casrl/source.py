"""The library's own source: every module loaded up front, and one fingerprint of what was loaded.

A forking worker imports the library once and forks a process per job.  A module that such a
process imports for itself is read from disk when the job first needs it (the methods and
models are imported lazily, by name), so an edit to the source tree while a study runs hands a
job half old and half new code: a configuration class without the field the new method reads,
failing an hour into the job, or worse, running.  Importing every module before the first fork
closes that gap: each job runs exactly what its parent loaded, and the fingerprint taken then
says which source that was, in the job's stored summary.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import pkgutil
from pathlib import Path

import casrl

PACKAGE_ROOT = Path(casrl.__file__).resolve().parent
LOADED_ENV = "CASRL_LIBRARY_SOURCE"  # set by load_pinned, inherited by every forked child


def source_fingerprint(root: Path | None = None) -> str:
    """SHA-256 (16 hex digits) over every ``.py`` file of the package: relative path and bytes, in path order."""
    root = Path(root) if root is not None else PACKAGE_ROOT
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(b"\0")
        digest.update(path.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()[:16]


def import_all() -> list[str]:
    """Imports every module of the package (environments, methods, models, CLI); returns their names."""
    names = [m.name for m in pkgutil.walk_packages(casrl.__path__, prefix="casrl.")]
    for name in names:
        importlib.import_module(name)
    return names


def load_pinned() -> str:
    """Every module imported, and the fingerprint of the source they were read from (also in ``LOADED_ENV``).

    Raises when the source changed while it was being read (the fingerprints before and after
    differ): what was loaded is then a mixture nobody can name, and the caller should not run it.
    """
    before = source_fingerprint()
    import_all()
    after = source_fingerprint()
    if before != after:
        raise RuntimeError(
            f"the library's source changed while it was being loaded ({before} -> {after}): "
            "start again once the edit is done"
        )
    os.environ[LOADED_ENV] = before
    return before


def loaded_fingerprint() -> str:
    """The fingerprint of the code this process runs: what ``load_pinned`` loaded (in this process or
    the parent it was forked from), else the source on disk now (a process that imports on demand)."""
    return os.environ.get(LOADED_ENV) or source_fingerprint()
