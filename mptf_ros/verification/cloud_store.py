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
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["KeyframeCloudStore", "CloudStoreError", "MapClouds", "map_clouds_folder", "default_cache_root",
           "reclaim_stale_folders"]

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
        #: the clouds of a map loaded from disk (read on demand), see :class:`MapClouds`
        self.archive: MapClouds | None = None
        # the node saves the map (describe or service thread) while its verify thread adds
        self._mutex = threading.RLock()
        reclaim_stale_folders(self.cache_root)  # at start: what crashed runs left behind

    def __len__(self) -> int:
        return len(self._memory) + len(self._on_disk) + (len(self.archive) if self.archive is not None else 0)

    def __contains__(self, keyframe_id: object) -> bool:
        return (keyframe_id in self._memory or keyframe_id in self._on_disk
                or (self.archive is not None and keyframe_id in self.archive))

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
        with self._mutex:
            self._forget(key)
            self._memory[key] = np.ascontiguousarray(points, dtype=np.float32)
            self._spill()

    def get(self, keyframe_id: int) -> np.ndarray:
        """The cloud of ``keyframe_id`` (read back from disk if spilled, or from a loaded map's
        clouds); ``KeyError`` if absent."""
        with self._mutex:
            return self._get(int(keyframe_id))

    def save_map(self, database_path: str | os.PathLike[str], voxel_size: float) -> Path:
        """Write every stored cloud beside the map file (:class:`MapClouds`): the ones a later
        localisation checks its candidates against."""
        with self._mutex:
            keys = [*self._memory, *self._on_disk]
            if self.archive is not None:
                keys += [k for k in self.archive.entries if k not in self._memory and k not in self._on_disk]
            return MapClouds.save(database_path, keys, self._get, voxel_size)

    def _get(self, key: int) -> np.ndarray:
        if key in self._memory:
            self._memory.move_to_end(key)
            return self._memory[key]
        path = self._on_disk.get(key)
        if path is None:
            if self.archive is not None and key in self.archive:
                return self.archive.get(key)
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


# --------------------------------------------------------------------------- map clouds

MAP_CLOUDS_FORMAT = "mptf_ros.MapClouds"
MAP_CLOUDS_VERSION = 1
MANIFEST = "manifest.json"


def map_clouds_folder(database_path: str | os.PathLike[str]) -> Path:
    """Where a map's keyframe clouds live: ``<database_path>.clouds/`` beside the map file (a
    symbolic link to the map is followed, so the clouds stay with its target)."""
    path = Path(os.path.realpath(database_path))
    return path.with_name(path.name + ".clouds")


class MapClouds:
    """The downsampled keyframe clouds of a saved map, so matches into it can be verified on
    another day: one ``keyframe_<id>.npy`` per keyframe in :func:`map_clouds_folder` and a
    ``manifest.json`` (format, version, voxel size, and the sha256 and point count of every
    file), written atomically. A file whose bytes do not match the manifest is never used
    (its keyframe cannot be verified) and a folder of another format version is refused.
    """

    def __init__(self, folder: Path, voxel_size: float, entries: dict[int, dict[str, object]]) -> None:
        self.folder, self.voxel_size, self.entries = folder, float(voxel_size), entries

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self.entries

    def __len__(self) -> int:
        return len(self.entries)

    @classmethod
    def open(cls, database_path: str | os.PathLike[str]) -> MapClouds | None:
        """The clouds saved with the map at ``database_path``, or None when it has none."""
        import json

        folder = map_clouds_folder(database_path)
        manifest = folder / MANIFEST
        if not manifest.is_file():
            return None
        try:
            head = json.loads(manifest.read_text())
        except (OSError, ValueError) as err:
            raise CloudStoreError(f"{manifest} is not readable: {err}") from err
        if not isinstance(head, dict) or head.get("format") != MAP_CLOUDS_FORMAT:
            raise CloudStoreError(f"{manifest} is not an mptf_ros map clouds manifest")
        if head.get("format_version") != MAP_CLOUDS_VERSION:
            raise CloudStoreError(f"{manifest} has format version {head.get('format_version')!r}; this mptf_ros reads "
                                  f"version {MAP_CLOUDS_VERSION}")
        entries = {int(k): v for k, v in dict(head.get("clouds", {})).items()}
        return cls(folder, float(head.get("voxel_size", 0.0)), entries)

    def get(self, keyframe_id: int) -> np.ndarray:
        """The cloud of a map keyframe; ``KeyError`` if absent, ``CloudStoreError`` if its file
        does not match the manifest."""
        import hashlib

        entry = self.entries[int(keyframe_id)]
        path = self.folder / f"keyframe_{int(keyframe_id)}.npy"
        try:
            data = path.read_bytes()
        except OSError as err:
            raise CloudStoreError(f"map cloud of keyframe {keyframe_id} unreadable: {err}") from err
        if hashlib.sha256(data).hexdigest() != entry.get("sha256"):
            raise CloudStoreError(f"map cloud of keyframe {keyframe_id} ({path}) does not match its checksum")
        import io

        pts = np.load(io.BytesIO(data))
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) != int(entry.get("points", -1)):
            raise CloudStoreError(f"map cloud of keyframe {keyframe_id} has shape {pts.shape}, not its manifest's")
        return pts.astype(np.float32, copy=False)

    @staticmethod
    def save(database_path: str | os.PathLike[str], keys: list[int], load: Any, voxel_size: float) -> Path:
        """Write the clouds of a map saved at ``database_path``: of the keyframe ``keys``, the
        ones not yet in the folder are read with ``load(key)`` and written, then the manifest
        lists exactly ``keys`` (atomically). Returns the folder."""
        import hashlib
        import io
        import json

        folder = map_clouds_folder(database_path)
        folder.mkdir(parents=True, exist_ok=True)
        old = MapClouds.open(database_path)
        known = dict(old.entries) if old is not None else {}
        entries: dict[int, dict[str, object]] = {}
        for key in keys:
            key = int(key)
            if key in known and (folder / f"keyframe_{key}.npy").is_file():
                entries[key] = known[key]
                continue
            try:
                pts = load(key)
            except CloudStoreError:
                continue  # a corrupt cloud of a loaded map: that keyframe stays unverifiable
            buf = io.BytesIO()
            np.save(buf, np.ascontiguousarray(pts, dtype=np.float32))
            data = buf.getvalue()
            tmp = folder / f".keyframe_{key}.npy.tmp-{os.getpid()}"
            tmp.write_bytes(data)
            os.replace(tmp, folder / f"keyframe_{key}.npy")
            entries[key] = {"sha256": hashlib.sha256(data).hexdigest(), "points": int(len(pts))}
        head = {"format": MAP_CLOUDS_FORMAT, "format_version": MAP_CLOUDS_VERSION, "voxel_size": float(voxel_size),
                "clouds": {str(k): v for k, v in sorted(entries.items())}}
        tmp = folder / f".{MANIFEST}.tmp-{os.getpid()}"
        with open(tmp, "w") as fh:
            fh.write(json.dumps(head))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, folder / MANIFEST)
        return folder
