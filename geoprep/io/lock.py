"""The workdir lock: one writing geoprep command per workdir at a time.

An advisory ``fcntl.flock`` on ``<workdir>/.geoprep.lock``, whose content names the
holder (pid, command, host, start time) for the message a second command prints. The
kernel drops the lock when its holder dies, however it dies (kill -9 included), so the
record a dead holder left is stale and simply taken over. Re-entrant within a process
(``demo`` runs several stages under one lock); processes forked by the holder (its pool
workers) share it until they exit.

Why ``fcntl`` and not the ``filelock`` package: the lock must live exactly as long as
the holder's processes and carry the holder's identity in the locked file; flock gives
both with no dependency, works on local filesystems and on NFS (Linux maps it to POSIX
locks), and there is no pid-liveness check to race.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from geoprep.errors import GeoprepError

LOCK_FILE = ".geoprep.lock"
_held: dict[Path, int] = {}
"""Workdirs this process holds -> nesting depth."""


def _holder(fd: int) -> str:
    """The lock record in words (best effort: the file may be mid-write)."""
    try:
        record = json.loads(os.pread(fd, 4096, 0).decode("utf-8"))
        return (f"`geoprep {record['command']}` (pid {record['pid']} on {record['host']}, "
                f"since {record['started']})")
    except (ValueError, KeyError, TypeError, OSError):
        return "another geoprep command (its record is unreadable)"


@contextlib.contextmanager
def workdir_lock(workdir: str | Path, command: str) -> Iterator[Path]:
    """Hold the lock of ``workdir`` (created if missing) while the block runs.

    Args:
        workdir: the workdir a command writes.
        command: the command's name for the record, e.g. ``"build-shards"``.

    Yields:
        The lock file's path.

    Raises:
        GeoprepError: another live process holds it (names its pid and command), or the
            filesystem refuses locks.
    """
    workdir = Path(workdir).resolve()
    path = workdir / LOCK_FILE
    if workdir in _held:
        _held[workdir] += 1
        try:
            yield path
        finally:
            _held[workdir] -= 1
        return
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise GeoprepError(f"cannot create the workdir lock: {exc.strerror}", path) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise GeoprepError(f"workdir is in use by {_holder(fd)}: wait for it to finish or "
                               "use another --workdir", workdir) from None
        except OSError as exc:
            raise GeoprepError(f"cannot lock the workdir ({exc.strerror}): its filesystem "
                               "does not support file locks", path) from None
        record = {"pid": os.getpid(), "command": command, "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode("utf-8"), 0)
        _held[workdir] = 1
        try:
            yield path
        finally:
            del _held[workdir]
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
