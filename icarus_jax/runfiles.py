"""Files of a run folder that survive kills and say what is wrong with them.

Writes are atomic (a temporary file, fsync, rename), so a kill leaves the old file or the new one,
never half of one. Reads of JSON files fail with one line naming the file and the problem. A
folder's checksums (`CHECKSUMS`, written last) tell a complete checkpoint from a truncated or
corrupted one. `disk_error` picks out the failures that are the disk's fault (full, read-only,
no permission), which the trainer reports in one line instead of a traceback.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

CHECKSUMS = "icarus_checksums.json"
CHECKSUM_FORMAT = 1

# errno values that mean "the disk will not take this write", not "the program is wrong".
DISK_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT, errno.EIO}
# The same conditions as tensorstore (orbax's array writer) words them: it does not raise OSError.
_DISK_MESSAGES = ("No space left on device", "Read-only file system", "Permission denied",
                  "Disk quota exceeded", "Input/output error")


class RunFileError(ValueError):
    """A file of a run is missing, truncated or garbled; the message names it and what is wrong."""


class DiskError(RuntimeError):
    """Writing into the run folder failed (disk full, read-only, no permission); the message says
    which write and what was kept."""


def disk_error(err: BaseException) -> str | None:
    """A short description ("No space left on device (ENOSPC)") when `err`, or an exception it was
    raised from, is a disk failure; None for anything else."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in DISK_ERRNOS:
            return f"{err.strerror or os.strerror(err.errno)} ({errno.errorcode.get(err.errno, err.errno)})"
        text = str(err)
        for message in _DISK_MESSAGES:
            if message in text:
                return message
        err = err.__cause__ or err.__context__
    return None


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # some filesystems do not open directories; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` so that a kill at any moment leaves either the old or the new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; run files and policies are meant to be shared
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


def write_json(path: str | os.PathLike, doc: Any) -> Path:
    return atomic_write(path, (json.dumps(doc, indent=2, default=float) + "\n").encode())


def read_json(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON object in `path`; RunFileError naming the file when it is missing or garbled."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise RunFileError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError) as err:
        raise RunFileError(f"{path}: unreadable ({err})") from None
    if not text.strip():
        raise RunFileError(f"{path}: empty (truncated?)")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise RunFileError(f"{path}: not valid JSON ({err.msg} at line {err.lineno} column {err.colno}; "
                           "truncated or edited?)") from None
    if not isinstance(doc, dict):
        raise RunFileError(f"{path}: holds a JSON {type(doc).__name__}, expected an object")
    return doc


def file_digest(path: Path) -> tuple[int, str]:
    """(bytes, sha256 hex) of a file, read in blocks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
            size += len(block)
    return size, h.hexdigest()


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name != CHECKSUMS)


def write_checksums(folder: str | os.PathLike) -> Path:
    """Record size and sha256 of every file under `folder` in `folder/CHECKSUMS`. Call it last,
    once everything else is written: its presence is what marks the folder complete."""
    folder = Path(folder)
    files = {}
    for p in _files(folder):
        with open(p, "rb") as f:  # flush the data before the checksum that vouches for it
            os.fsync(f.fileno())
        size, digest = file_digest(p)
        files[p.relative_to(folder).as_posix()] = {"bytes": size, "sha256": digest}
    return write_json(folder / CHECKSUMS, {"format": CHECKSUM_FORMAT, "algorithm": "sha256", "files": files})


def verify_checksums(folder: str | os.PathLike) -> str | None:
    """None when every file `folder/CHECKSUMS` lists is there and matches; else what is wrong."""
    folder = Path(folder)
    if not (folder / CHECKSUMS).is_file():
        return f"no {CHECKSUMS}: its save did not finish"
    try:
        files = read_json(folder / CHECKSUMS)["files"]
        items = [(str(rel), int(m["bytes"]), str(m["sha256"])) for rel, m in files.items()]
    except (RunFileError, KeyError, TypeError, ValueError, AttributeError):
        return f"{CHECKSUMS} is garbled"
    if not items:
        return f"{CHECKSUMS} lists no files"
    for rel, size, digest in items:
        p = folder / rel
        if not p.is_file():
            return f"{rel} is missing"
        actual = p.stat().st_size
        if actual != size:
            return f"{rel} has {actual} bytes, {size} were written (truncated?)"
        if file_digest(p)[1] != digest:
            return f"{rel} does not match its checksum (corrupted)"
    return None
