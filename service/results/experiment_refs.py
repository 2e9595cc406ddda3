"""An experiment named the way a reader has it: a committed export folder, or an id in a live store.

The study tables and the probe comparisons are rebuilt from the exports committed under
``docs/data/`` long after the store that ran them is gone, and read from a live store while a
study runs.  Both readers take the same references, so one command works on either: every
folder is imported into one fresh SQLite store under ``scratch`` (an import is idempotent,
so a folder named twice is read once), and plain ids are read where ``database_url`` points.
A reference is an id only when it has an id's shape (``exp_`` and 16 hex digits); anything
else must be an export folder, so a mistyped path is named as one and never sends the reader
to a store it did not mean.  Mixing the two is refused: the ids would name experiments in a
store the folders are not in.  Two different folders holding one experiment (an older and a
newer export of a study that spans sessions) are refused too: imported into one store they
would merge into one experiment, and a comparison of the two would compare it with itself.
"""

from __future__ import annotations

import re
from pathlib import Path

from service.core.db import Database, migrate
from service.core.settings import Settings
from service.experiments.submit import EXPERIMENT_ID
from service.results.transfer import import_export, read_manifest


def is_export(ref: str) -> bool:
    return Path(ref).is_dir()


def is_experiment_id(ref: str) -> bool:
    return re.fullmatch(EXPERIMENT_ID, ref) is not None


def _check_refs(refs: list[str]) -> list[str]:
    """The folders among ``refs`` (all or none of them); ValueError naming what is neither or mixed."""
    if not refs or "" in refs:
        raise ValueError("an empty experiment reference (a trailing comma?): name an export folder or an id")
    if wrong := [r for r in refs if not is_experiment_id(r) and not is_export(r)]:
        raise ValueError(f"{wrong}: no such export folder (an experiment id is exp_ and 16 hex digits)")
    folders = [r for r in refs if not is_experiment_id(r)]
    if folders and len(folders) != len(refs):
        ids = [r for r in refs if is_experiment_id(r)]
        raise ValueError(f"{ids}: not export folders; name every experiment by its export folder, "
                         "or every one by its id in one store (--database-url)")
    return folders


def open_experiments(refs: list[str], database_url: str | None, scratch: Path) -> tuple[Database, list[str]]:
    """The store that holds ``refs`` and their experiment ids, in the order given.

    ValueError (naming the reference) for a reference that is neither an id nor a folder, a mix of
    the two, an export that cannot be read, or two folders of one experiment.
    """
    if not _check_refs(refs):
        return Database.from_url(database_url or Settings().resolved_database_url), list(refs)
    ids: dict[Path, str] = {}
    for ref in refs:
        try:
            ids[Path(ref).resolve()] = str(read_manifest(Path(ref))["experiment"]["id"])
        except (ValueError, OSError, KeyError) as exc:
            raise ValueError(f"{ref}: not a readable export: {exc}") from exc
    by_id: dict[str, list[str]] = {}
    for path, experiment_id in ids.items():
        by_id.setdefault(experiment_id, []).append(str(path))
    if twice := {e: paths for e, paths in by_id.items() if len(paths) > 1}:
        raise ValueError(f"{twice}: different folders hold one experiment; name the newest export only")
    db = Database.from_url(f"sqlite:///{scratch / 'experiments.db'}")
    migrate(db.engine)
    for ref in dict.fromkeys(refs):
        try:
            import_export(db, Path(ref))
        except ValueError as exc:
            raise ValueError(f"{ref}: {exc}") from exc
    return db, [ids[Path(ref).resolve()] for ref in refs]


def open_or_exit(refs: list[str], database_url: str | None, scratch: Path) -> tuple[Database, list[str]]:
    """:func:`open_experiments` for a command line: a bad reference ends the command with its message."""
    try:
        return open_experiments(refs, database_url, scratch)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
