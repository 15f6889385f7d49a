"""Downsampled keyframe clouds kept for verification: newest in memory, older on disk, bounded.

Verification needs the cloud of every keyframe a later query may match, which on a long drive
is more than memory should hold. :class:`KeyframeCloudStore` keeps the most recently used
``max_in_memory`` clouds in memory and spills the others as ``.npy`` files into a folder of
its own; beyond ``max_on_disk`` files the oldest are deleted (counted in ``evicted``: those
keyframes can no longer be verified).

The spill folders live under one documented root, ``$MPTF_CACHE_DIR`` or
``$XDG_CACHE_HOME/mptf_ros/keyframes`` (``~/.cache/mptf_ros/keyframes``), one folder per
process, each holding a lock file that its process keeps locked (``flock``) while it lives.
A new store removes every folder whose lock it can take: the folders of processes that died
without cleaning up (a crash, SIGKILL) are reclaimed by the next run.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

__all__ = ["KeyframeCloudStore", "CloudStoreError", "default_cache_root", "reclaim_stale_folders"]

LOCK_NAME = ".lock"
#: A folder without its lock file is still being created by a starting process, unless older.
CREATION_GRACE_S = 60.0


class CloudStoreError(RuntimeError):
    """A stored cloud cannot be written or read."""


def default_cache_root() -> Path:
    """``$MPTF_CACHE_DIR``, else ``$XDG_CACHE_HOME/mptf_ros/keyframes``, else ``~/.cache/...``."""
    if os.environ.get("MPTF_CACHE_DIR"):
        return Path(os.environ["MPTF_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mptf_ros" / "keyframes"


def reclaim_stale_folders(root: Path) -> list[Path]:
    """Remove the spill folders under ``root`` whose owning process is gone; returns them."""
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    for folder in root.iterdir():
        if not folder.is_dir() or folder.is_symlink():
            continue
        lock = folder / LOCK_NAME
        try:
            if not lock.exists():
                if time.time() - folder.stat().st_mtime > CREATION_GRACE_S:
                    shutil.rmtree(folder, ignore_errors=True)
                    removed.append(folder)
                continue
            with open(lock, "rb") as fh:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    continue  # its process is alive
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(folder)
        except OSError:
            continue  # vanished meanwhile, or not ours to read
    return removed


class KeyframeCloudStore:
    """``(M, 3) float32`` clouds by keyframe id: an LRU in memory, spilled to disk beyond it.

    ``max_in_memory`` clouds stay in memory (least recently used spill first); at most
    ``max_on_disk`` are kept on disk (the oldest spilled are deleted and counted in
    ``evicted``). ``cache_root``: where the spill folder is made (default
    :func:`default_cache_root`); the folder is created on the first spill and removed by
    :meth:`close`.
    """

    def __init__(self, max_in_memory: int = 2000, max_on_disk: int = 20000, cache_root: str | Path | None = None) -> None:
        if max_in_memory < 0 or max_on_disk < 0:
            raise ValueError(f"need max_in_memory >= 0 and max_on_disk >= 0, got {max_in_memory}, {max_on_disk}")
        self.max_in_memory = int(max_in_memory)
        self.max_on_disk = int(max_on_disk)
        self.cache_root = Path(cache_root) if cache_root else default_cache_root()
        self.evicted = 0
        self._memory: OrderedDict[int, np.ndarray] = OrderedDict()
        self._on_disk: OrderedDict[int, Path] = OrderedDict()
        self._folder: Path | None = None
        self._lock_file: object | None = None
        reclaim_stale_folders(self.cache_root)  # at start: what crashed runs left behind

    def __len__(self) -> int:
        return len(self._memory) + len(self._on_disk)

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self._memory or keyframe_id in self._on_disk

    @property
    def in_memory(self) -> int:
        return len(self._memory)

    @property
    def on_disk(self) -> int:
        return len(self._on_disk)

    @property
    def folder(self) -> Path | None:
        """The spill folder of this store (``None`` until the first spill)."""
        return self._folder

    def add(self, keyframe_id: int, points: np.ndarray) -> None:
        """Store the cloud of ``keyframe_id`` (replacing an older one)."""
        key = int(keyframe_id)
        self._forget(key)
        self._memory[key] = np.ascontiguousarray(points, dtype=np.float32)
        self._spill()

    def get(self, keyframe_id: int) -> np.ndarray:
        """The cloud of ``keyframe_id`` (read back from disk if spilled); ``KeyError`` if absent."""
        key = int(keyframe_id)
        if key in self._memory:
            self._memory.move_to_end(key)
            return self._memory[key]
        path = self._on_disk.get(key)
        if path is None:
            raise KeyError(key)
        try:
            pts = np.load(path)
        except (OSError, ValueError) as err:
            raise CloudStoreError(f"cannot read the stored cloud of keyframe {key} from {path}: {err}") from err
        if self.max_in_memory > 0:
            del self._on_disk[key]
            path.unlink(missing_ok=True)
            self._memory[key] = pts
            self._spill()
        return pts

    def close(self) -> None:
        """Drop every cloud and remove the spill folder."""
        self._memory.clear()
        self._on_disk.clear()
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None
        if self._lock_file is not None:
            self._lock_file.close()  # type: ignore[attr-defined]
            self._lock_file = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass

    def _forget(self, key: int) -> None:
        self._memory.pop(key, None)
        path = self._on_disk.pop(key, None)
        if path is not None:
            path.unlink(missing_ok=True)

    def _spill(self) -> None:
        while len(self._memory) > self.max_in_memory:
            key, pts = self._memory.popitem(last=False)
            if self.max_on_disk == 0:
                self.evicted += 1
                continue
            folder = self._spill_folder()
            path = folder / f"keyframe_{key}.npy"
            try:
                np.save(path, pts)
            except OSError as err:
                raise CloudStoreError(f"cannot write the cloud of keyframe {key} to {folder}: {err}") from err
            self._on_disk[key] = path
            while len(self._on_disk) > self.max_on_disk:
                _, old = self._on_disk.popitem(last=False)
                old.unlink(missing_ok=True)
                self.evicted += 1

    def _spill_folder(self) -> Path:
        if self._folder is None:
            try:
                self.cache_root.mkdir(parents=True, exist_ok=True)
                folder = self.cache_root / f"{os.getpid()}-{os.urandom(4).hex()}"
                folder.mkdir()
                lock = open(folder / LOCK_NAME, "wb")  # noqa: SIM115 - held open while we live
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                raise CloudStoreError(f"cannot make a keyframe spill folder under {self.cache_root}: {err}") from err
            self._folder, self._lock_file = folder, lock
        return self._folder
