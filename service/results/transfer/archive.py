"""An export folder as one gzipped tar, for ``POST /experiments/import``; unpacking an upload is where
untrusted bytes first reach the disk, so every cap is counted as the data streams."""

from __future__ import annotations

import io
import shutil
from pathlib import Path
from typing import Any

from zlib import error as zlib_error

from service.results.transfer.layout import MANIFEST, ArchiveTooLarge, ExportError

#: the largest export POST /experiments/import accepts
MAX_ARCHIVE_BYTES = 2 << 30
#: what an archive may unpack to by default (the settings ``CASRL_IMPORT_MAX_BYTES`` / ``_MEMBERS`` override them)
DEFAULT_IMPORT_MAX_BYTES = 4 << 30
DEFAULT_IMPORT_MAX_MEMBERS = 50_000


def pack(root: Path, target: Path) -> None:
    """An export folder as a gzipped tar (``target``), paths relative to the folder."""
    import tarfile

    with tarfile.open(target, "w:gz") as tar:
        for path in sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith(".")):
            tar.add(path, arcname=path.relative_to(root).as_posix(), recursive=False)


class _Capped(io.RawIOBase):
    """The decompressed archive, read through a count: past ``limit`` bytes it raises.

    This bounds everything ``tarfile`` reads (headers and padding included, which it may
    hold in memory), not only the members' contents, so a small archive of long headers
    or zeros cannot expand without limit either.
    """

    def __init__(self, inner: Any, limit: int) -> None:
        self.inner, self.limit, self.count = inner, limit, 0

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        data = self.inner.read(len(buffer))
        self.count += len(data)
        if self.count > self.limit:
            raise ArchiveTooLarge(f"the archive unpacks to more than {self.limit} bytes")
        buffer[: len(data)] = data
        return len(data)


def unpack(
    archive: Path, target: Path, max_bytes: int = DEFAULT_IMPORT_MAX_BYTES, max_members: int = DEFAULT_IMPORT_MAX_MEMBERS
) -> int:
    """Extract an uploaded export into ``target`` (an empty folder); returns the bytes written.

    Only plain files and folders, at safe paths under ``target`` (the 'data' filter; links,
    devices and sparse files are refused).  At most ``max_members`` members and
    ``max_bytes`` bytes of content, counted as the content streams to disk, never taken
    from the headers: past either cap the extraction stops, everything it wrote is removed,
    and :class:`ArchiveTooLarge` says which cap (settings ``CASRL_IMPORT_MAX_BYTES``,
    ``CASRL_IMPORT_MAX_MEMBERS``).
    """
    import gzip
    import tarfile

    target.mkdir(parents=True, exist_ok=True)
    base = target.resolve()
    written, members = 0, 0
    # the tar stream itself (headers, padding) may exceed the content by 1 KiB per member, plus its end blocks
    stream_limit = max_bytes + 1024 * (max_members + 1) + (1 << 20)
    try:
        with gzip.open(archive, "rb") as raw, io.BufferedReader(_Capped(raw, stream_limit), 1 << 16) as capped:
            with tarfile.open(fileobj=capped, mode="r|") as tar:
                for member in tar:
                    members += 1
                    if members > max_members:
                        raise ArchiveTooLarge(f"the archive holds more than {max_members} members")
                    if not (member.isfile() or member.isdir()) or member.issparse():
                        raise ExportError(f"archive refused: {member.name[:200]!r} is not a plain file or folder")
                    try:
                        safe = tarfile.data_filter(member, str(base))  # no absolute path, no '..', no device
                    except tarfile.FilterError as exc:
                        raise ExportError(f"archive refused: {exc}") from exc
                    path = base / safe.name
                    if not path.resolve().is_relative_to(base):
                        raise ExportError(f"archive refused: {member.name[:200]!r} is outside the export")
                    if member.isdir():
                        path.mkdir(parents=True, exist_ok=True)
                        continue
                    path.parent.mkdir(parents=True, exist_ok=True)
                    source = tar.extractfile(member)
                    assert source is not None
                    with path.open("xb") as out:
                        while block := source.read(1 << 20):
                            if written + len(block) > max_bytes:  # checked before the block reaches the disk
                                raise ArchiveTooLarge(f"the archive unpacks to more than {max_bytes} bytes")
                            out.write(block)
                            written += len(block)
    except ArchiveTooLarge as exc:
        _empty(target)
        refused = ArchiveTooLarge(f"{exc} (this service's limit; CASRL_IMPORT_MAX_BYTES / CASRL_IMPORT_MAX_MEMBERS)")
        refused.written = written  # what had reached the disk when it stopped (all of it removed)
        raise refused from None
    except FileExistsError as exc:
        _empty(target)
        raise ExportError("archive refused: it holds a file twice") from exc
    except (tarfile.TarError, EOFError, gzip.BadGzipFile, zlib_error) as exc:
        _empty(target)
        raise ExportError(f"not a gzipped tar archive ({type(exc).__name__}: {exc})") from exc
    except BaseException:
        _empty(target)
        raise
    entries = [p for p in target.iterdir()]
    if len(entries) == 1 and entries[0].is_dir() and not (target / MANIFEST).exists():
        for p in entries[0].iterdir():  # a folder packed with its own name on top
            p.rename(target / p.name)
    return written


def _empty(folder: Path) -> None:
    """Removes what an extraction wrote into ``folder`` (the folder stays)."""
    for entry in folder.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
