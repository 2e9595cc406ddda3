"""The library's source pin: every module loaded before a worker forks, and a fingerprint that names it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from casrl import source
from casrl.source import LOADED_ENV, import_all, load_pinned, loaded_fingerprint, source_fingerprint


def _module_names(root: Path) -> set[str]:
    names = set()
    for path in root.rglob("*.py"):
        parts = ("casrl",) + path.relative_to(root).with_suffix("").parts
        names.add(".".join(parts[:-1]) if parts[-1] == "__init__" else ".".join(parts))
    return names - {"casrl"}


def test_import_all_loads_every_module_of_the_package() -> None:
    """Nothing is left for a forked job to read from disk later: every file's module is imported."""
    assert set(import_all()) == _module_names(source.PACKAGE_ROOT)
    assert not torch.cuda.is_initialized()  # loading the library in a forking parent leaves CUDA alone


def test_the_fingerprint_names_the_bytes_and_only_the_bytes(tmp_path: Path) -> None:
    copy = tmp_path / "casrl"
    shutil.copytree(source.PACKAGE_ROOT, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert source_fingerprint(copy) == source_fingerprint()  # where it lives does not matter
    (copy / "__pycache__").mkdir(exist_ok=True)
    (copy / "__pycache__" / "stale.pyc").write_bytes(b"\0")
    (copy / "notes.txt").write_text("not source")
    assert source_fingerprint(copy) == source_fingerprint()
    with open(copy / "methods" / "casrl.py", "a") as f:
        f.write("\n# one comment\n")
    assert source_fingerprint(copy) != source_fingerprint()


def test_load_pinned_records_what_it_loaded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(LOADED_ENV, "")  # recorded, so the pin load_pinned sets below is undone after the test
    monkeypatch.delenv(LOADED_ENV)
    assert loaded_fingerprint() == source_fingerprint()  # no pin: the source on disk
    pinned = load_pinned()
    assert pinned == source_fingerprint()
    monkeypatch.setenv(LOADED_ENV, "0123456789abcdef")  # a forked child reads its parent's pin, not the disk
    assert loaded_fingerprint() == "0123456789abcdef"


def test_load_pinned_refuses_a_source_that_changed_while_it_loaded(tmp_path: Path) -> None:
    """An edit that lands while the modules are being read leaves a mixture nobody can name: no pin, an error."""
    shutil.copytree(source.PACKAGE_ROOT, tmp_path / "casrl", ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "casrl" / "zz_editor.py").write_text(  # imported last of the top level: an edit mid-load
        "from pathlib import Path\n"
        "with open(Path(__file__).parent / 'methods' / 'casrl.py', 'a') as f:\n"
        "    f.write('\\n# edited while loading\\n')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    env.pop(LOADED_ENV, None)
    done = subprocess.run([sys.executable, "-c", "from casrl.source import load_pinned; load_pinned()"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    assert "changed while it was being loaded" in done.stderr
