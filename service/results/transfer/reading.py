"""An export folder read back and verified, trusting nothing in it: the manifest's names confined to the
folder, every file by its SHA-256, every job id by the digest it must be."""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.core import jobs as transitions
from service.core.artifacts import safe_component
from service.results.transfer.layout import (
    EXPORT_FILE, FORMAT, MANIFEST, REQUIRED, VERSION, ExportError, sha256_of,
)

@dataclass
class Export:
    root: Path
    manifest: dict[str, Any]
    jobs: list[dict[str, Any]]

    @property
    def experiment(self) -> dict[str, Any]:
        return self.manifest["experiment"]

    @property
    def experiment_id(self) -> str:
        return str(self.experiment["id"])


def read_manifest(root: Path) -> dict[str, Any]:
    path = root / MANIFEST
    if path.is_symlink() or not path.is_file():
        raise ExportError(f"no {MANIFEST} in the folder: not an export, or one that did not finish")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"{MANIFEST} is not JSON: {exc}") from exc
    if not isinstance(manifest, dict):
        raise ExportError(f"{MANIFEST} does not hold an object")
    if manifest.get("format") != FORMAT:
        raise ExportError(f"{MANIFEST}: format {manifest.get('format')!r} is not {FORMAT!r}")
    if int(manifest.get("version", 0)) > VERSION:
        raise ExportError(f"{MANIFEST}: version {manifest.get('version')} is newer than this service reads ({VERSION})")
    return manifest


def _inside(root: Path, rel: Any) -> Path:
    """The file ``rel`` of the export in ``root``, confined to it: a name an export holds, no link on the way.

    The check is made on the name first and then on the folder's own entries (``lstat``,
    never following a link), so nothing outside the folder is opened, hashed or even
    looked up, and every refusal reads the same: it never says whether a path exists.
    """
    refused = ExportError(f"{MANIFEST} lists {str(rel)[:200]!r}, which is not a plain file of the export")
    if not isinstance(rel, str) or not EXPORT_FILE.match(rel):
        raise refused
    parts = rel.split("/")  # no empty, "." or ".." part: EXPORT_FILE's names start with a letter or digit
    path = root
    for part in parts:
        path = path / part
        if path.is_symlink():
            raise refused
    base = root.resolve()
    resolved = path.resolve()
    if not resolved.is_relative_to(base) or not path.is_file():
        raise refused
    return path


def open_export(root: Path) -> Export:
    """Read and verify an export: every file listed in the manifest, by SHA-256, all inside the folder."""
    root = Path(root)
    manifest = read_manifest(root)
    files = manifest.get("files")
    if not isinstance(files, dict) or any(name not in files for name in REQUIRED):
        raise ExportError(f"{MANIFEST} must list {', '.join(REQUIRED)}")
    checked = {rel: _inside(root, rel) for rel in sorted(files)}  # every name before any file is read
    for rel, path in checked.items():
        meta = files[rel]
        if not isinstance(meta, dict) or sha256_of(path) != meta.get("sha256"):
            raise ExportError(f"{rel} does not match its SHA-256 in {MANIFEST} (edited or truncated)")
    try:
        jobs = json.loads(checked["jobs.json"].read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"jobs.json is not JSON: {exc}") from exc
    if not isinstance(jobs, list) or not all(isinstance(j, dict) for j in jobs):
        raise ExportError("jobs.json does not hold a list of jobs")
    exp_id = str(manifest["experiment"]["id"])
    safe_component(exp_id)
    for j in jobs:
        safe_component(j["id"])
        if j["id"] != transitions.job_id_for(exp_id, j["env"], j["method"], int(j["seed"])):
            raise ExportError(f"job {j['id']} is not the id of {exp_id}/{j['env']}/{j['method']}/{j['seed']}")
    return Export(root, manifest, jobs)


def csv_rows(path: Path, columns: tuple[str, ...]) -> Iterator[dict[str, str]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != columns:
            raise ExportError(f"{path}: columns {reader.fieldnames} are not {list(columns)}")
        yield from reader
