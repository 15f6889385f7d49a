"""One writer per map: an advisory lock on a sidecar file beside the map.

A node or a replay that maps into ``database_path`` holds ``<map>.lock`` (``flock``, exclusive)
for as long as it runs; a second writer is refused at start with one line naming the holder's
pid. The operating system releases the lock when the holder dies, however it dies, so a
crashed run never leaves the map locked. The file itself stays (removing a lock file others
may be opening is a race); only the lock on it counts. Readers (``mode: localization``) take
no lock.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from mptf_ros.database.fileformat import DatabaseError

__all__ = ["MapLock", "MapLockError", "lock_path"]


class MapLockError(DatabaseError):
    """The map is open for writing by another process."""


def lock_path(database_path: str | os.PathLike[str]) -> Path:
    """``<map>.lock`` beside the map file (a symbolic link to the map is followed)."""
    path = Path(os.path.realpath(database_path))
    return path.with_name(path.name + ".lock")


class MapLock:
    """The write lock of the map at ``database_path``; :meth:`acquire` or refuse."""

    def __init__(self, database_path: str | os.PathLike[str]) -> None:
        self.map_path = Path(database_path)
        self.path = lock_path(database_path)
        self._file = None

    @property
    def held(self) -> bool:
        return self._file is not None

    def acquire(self) -> MapLock:
        """Take the lock (the map's folder is created if needed); :class:`MapLockError` with
        the holder's pid when another process has it, ``DatabaseError`` when the folder cannot
        be written."""
        if self._file is not None:
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fh = open(self.path, "a+")  # noqa: SIM115 - held open while we hold the lock
        except OSError as err:
            raise DatabaseError(f"cannot open the lock {self.path} of map {self.map_path}: {err.strerror or err}") from err
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise MapLockError(f"map {self.map_path} is open for writing by another process (pid {holder}, lock "
                               f"{self.path}): stop it, or give this one another database_path") from None
        except OSError as err:
            fh.close()
            raise DatabaseError(f"cannot lock {self.path}: {err.strerror or err}") from err
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._file = fh
        return self

    def release(self) -> None:
        if self._file is not None:
            try:
                self._file.seek(0)
                self._file.truncate()
            except OSError:
                pass
            self._file.close()  # closing releases the flock
            self._file = None
