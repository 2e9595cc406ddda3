"""An experiment named the way a reader has it: a committed export folder, or an id in a live store.

The study tables and the probe comparisons are rebuilt from the exports committed under
``docs/data/`` long after the store that ran them is gone, and read from a live store while a
study runs.  Both readers take the same references, so one command works on either: every
folder is imported into one fresh SQLite store under ``scratch`` (an import is idempotent,
so a folder named twice is read once), and plain ids are read where ``database_url`` points.
Mixing the two is refused: the ids would name experiments in a store the folders are not in.
"""

from __future__ import annotations

from pathlib import Path

from service.core.db import Database, migrate
from service.core.settings import Settings
from service.results.transfer import import_export, read_manifest


def is_export(ref: str) -> bool:
    return Path(ref).is_dir()


def open_experiments(refs: list[str], database_url: str | None, scratch: Path) -> tuple[Database, list[str]]:
    """The store that holds ``refs`` and their experiment ids, in the order given."""
    if missing := [r for r in refs if "/" in r and not is_export(r)]:
        raise ValueError(f"{missing}: no such export folder")  # an id has no slash: this was meant as a path
    folders = [r for r in refs if is_export(r)]
    if folders and len(folders) != len(refs):
        ids = [r for r in refs if not is_export(r)]
        raise ValueError(f"{ids}: not export folders; name every experiment by its export folder, "
                         "or every one by its id in one store (--database-url)")
    if not folders:
        return Database.from_url(database_url or Settings().resolved_database_url), list(refs)
    db = Database.from_url(f"sqlite:///{scratch / 'experiments.db'}")
    migrate(db.engine)
    out = []
    for ref in refs:
        import_export(db, Path(ref))
        out.append(str(read_manifest(Path(ref))["experiment"]["id"]))
    return db, out


def open_experiment(ref: str, database_url: str | None, scratch: Path) -> tuple[Database, str]:
    """One reference: the store and the experiment id."""
    db, (experiment_id,) = open_experiments([ref], database_url, scratch)
    return db, experiment_id
