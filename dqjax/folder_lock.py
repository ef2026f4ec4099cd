"""One writer per sweep folder: an OS file lock on ``<folder>/.lock``.

:class:`FolderLock` takes ``fcntl.flock(LOCK_EX | LOCK_NB)`` on ``<folder>/.lock`` and writes the
holder's pid, host and start time into the file. A second process that asks for the same folder
(a plain run, ``--resume`` or ``--overwrite``) gets a one-line :class:`~dqjax.config.ConfigError`
naming the holder instead of waiting or sharing the folder.

The kernel releases a flock when its holder's file descriptor is closed, including when the
process dies (killed, crashed, out of memory), so a lock file left behind by a dead sweep is not
a lock: the next run simply locks it again and rewrites the holder. The file itself is never
deleted (deleting a lock file while another process has it open lets two processes lock two
different files of the same name); on release it is emptied, so a file that still names a holder
and is not locked was left by a process that died.

flock is advisory (it only stops processes that ask for it, i.e. other sweeps) and works on local
file systems and on NFS (Linux emulates it with byte-range locks there).
"""

from __future__ import annotations

import datetime
import errno
import fcntl
import json
import os
import socket
from pathlib import Path
from types import TracebackType

from dqjax.config import ConfigError

__all__ = ["FolderLock", "LOCK_FILE", "read_holder"]

LOCK_FILE = ".lock"


def read_holder(folder: str | Path, name: str = LOCK_FILE) -> dict[str, object]:
    """The holder recorded in ``<folder>/.lock`` (or another lock file ``name``; ``{}`` if none
    or unreadable)."""
    try:
        text = (Path(folder) / name).read_text()
        holder = json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


def _describe(holder: dict[str, object]) -> str:
    if not holder:
        return "another process (no holder recorded yet)"
    return (
        f"pid {holder.get('pid', '?')}@{holder.get('host', '?')} since {holder.get('since', '?')}"
    )


class FolderLock:
    """Context manager: hold the exclusive lock of a sweep folder (created if needed).

    Raises (on enter):
        ConfigError: the folder is locked by another process (the message names the holder:
            pid@host and the time it started), or the lock file cannot be created.
    """

    def __init__(self, folder: str | Path, purpose: str = "sweep", name: str = LOCK_FILE) -> None:
        self.folder = Path(folder)
        self.path = self.folder / name
        self.name = name
        self.purpose = purpose
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> FolderLock:
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this FolderLock")
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
            raise ConfigError(f"cannot create the lock file {str(self.path)!r}: {reason}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                reason = exc.strerror or type(exc).__name__
                raise ConfigError(f"cannot lock {str(self.path)!r}: {reason}") from None
            raise ConfigError(
                f"output folder {str(self.folder)!r} is in use by another {self.purpose}: "
                f"{_describe(read_holder(self.folder, self.name))}; wait for it to finish, or use "
                "another "
                "--out"
            ) from None
        # Ours now (a holder recorded in the file, if any, has died): record this process.
        since = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": since}
        data = (json.dumps(holder) + "\n").encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)  # no holder recorded: the folder is free
        except OSError:
            pass
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()
