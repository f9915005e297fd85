"""One writer per run: an exclusive lock on `RUN/run.lock`, which names its owner (pid, host).

The lock is an `flock` on the file, which the kernel releases when its owner dies, however it
dies: a lock whose file is still there but which nobody holds is stale (its process was killed)
and is taken over with a line saying so. Where `flock` is not supported, a lock naming a pid that
no longer exists on this host is taken as stale instead.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import time
from pathlib import Path
from typing import Callable

try:
    import fcntl
except ImportError:  # not POSIX: fall back to the pid check alone
    fcntl = None

LOCK_NAME = "run.lock"


class RunInUse(ValueError):
    """Another process is writing this run."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _owner_text(owner: dict) -> str:
    started = owner.get("started")
    since = f" since {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(started))}" if started else ""
    return f"pid {owner.get('pid', '?')} on {owner.get('host', '?')}{since}"


class RunLock:
    """`with RunLock(run_dir): ...` holds the run for this process; RunInUse if another has it."""

    def __init__(self, run_dir: str | os.PathLike, log: Callable[[str], None] = print):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._log = log
        self._fd: int | None = None

    def _read_owner(self, fd: int) -> dict:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            doc = json.loads(os.read(fd, 4096).decode() or "{}")
            return doc if isinstance(doc, dict) else {}
        except (OSError, ValueError):
            return {}  # empty or torn: its writer was killed while taking the lock

    def acquire(self) -> "RunLock":
        self.run_dir.mkdir(parents=True, exist_ok=True)
        host = socket.gethostname()
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            flocked = False
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    flocked = True
                except BlockingIOError:
                    owner = self._read_owner(fd)
                    os.close(fd)
                    raise RunInUse(f"{self.run_dir} is in use by {_owner_text(owner)} (lock {self.path}); "
                                   "one process writes a run at a time") from None
                except OSError as err:
                    if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                        os.close(fd)
                        raise
            try:  # the previous owner may have removed the file after we opened it: open it anew
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        owner = self._read_owner(fd)
        pid = owner.get("pid")
        if isinstance(pid, int) and pid != os.getpid():
            alive_here = owner.get("host") == host and _pid_alive(pid)
            if not flocked and (alive_here or owner.get("host") != host):
                os.close(fd)
                raise RunInUse(f"{self.run_dir} may be in use by {_owner_text(owner)} (lock {self.path}, "
                               "not checkable on this filesystem); delete the lock if that process is gone")
            self._log(f"{self.run_dir}: taking over the stale lock of {_owner_text(owner)} "
                      "(that process is gone)")
        doc = json.dumps({"pid": os.getpid(), "host": host, "started": time.time()}).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, doc, 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.unlink(self.path)  # while still holding it: a waiter then sees the file is gone
        except OSError:
            pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
