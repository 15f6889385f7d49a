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

__all__ = ["KeyframeCloudStore", "CloudStoreError", "MapClouds", "MapError", "map_clouds_folder", "default_cache_root",
           "reclaim_stale_folders", "make_locked_folder", "remove_stale_temps"]

LOCK_NAME = ".lock"
#: A folder without its lock file is still being created by a starting process, unless older.
CREATION_GRACE_S = 60.0


class CloudStoreError(OSError):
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


def make_locked_folder(root: Path) -> tuple[Path, Any]:
    """A new folder ``<pid>-<random>`` under ``root`` with its lock file taken: ``(folder,
    open lock file)``; the lock lasts while the file stays open (the process lives)."""
    try:
        root.mkdir(parents=True, exist_ok=True)
        folder = root / f"{os.getpid()}-{os.urandom(4).hex()}"
        folder.mkdir()
        lock = open(folder / LOCK_NAME, "wb")  # noqa: SIM115 - held open while we live
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        raise CloudStoreError(f"cannot make a keyframe spill folder under {root}: {err}") from err
    return folder, lock


class KeyframeCloudStore:
    """``(M, 3) float32`` clouds by keyframe id: an LRU in memory, spilled to disk beyond it.

    ``max_in_memory`` clouds stay in memory (least recently used spill first); at most
    ``max_on_disk`` are kept on disk (the oldest spilled are deleted and counted in
    ``evicted``). ``cache_root``: where the spill folder is made (default
    :func:`default_cache_root`); the folder is created on the first spill and removed by
    :meth:`close`. ``journal``: a folder owned (and locked) by someone else, usually the
    parent of a verification worker: every cloud is written there as it is added, so a
    worker that dies and is started again on the same journal finds every cloud again; the
    store then never deletes that folder.
    """

    def __init__(self, max_in_memory: int = 2000, max_on_disk: int = 20000, cache_root: str | Path | None = None,
                 journal: str | Path | None = None) -> None:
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
        self.journal = Path(journal) if journal else None
        #: the clouds of a map loaded from disk (read on demand), see :class:`MapClouds`
        self.archive: MapClouds | None = None
        # the node saves the map (describe or service thread) while its verify thread adds
        self._mutex = threading.RLock()
        reclaim_stale_folders(self.cache_root)  # at start: what crashed runs left behind
        if self.journal is not None:
            self._folder = self.journal
            files = sorted(self.journal.glob("keyframe_*.npy"), key=lambda f: f.stat().st_mtime_ns)
            for f in files:  # a worker started again: the clouds its predecessor wrote
                try:
                    self._on_disk[int(f.stem.split("_", 1)[1])] = f
                except ValueError:
                    continue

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
        pts = np.ascontiguousarray(points, dtype=np.float32)
        with self._mutex:
            self._forget(key)
            if self.journal is not None:
                self._write(key, pts)
            self._memory[key] = pts
            self._spill()

    def get(self, keyframe_id: int) -> np.ndarray:
        """The cloud of ``keyframe_id`` (read back from disk if spilled, or from a loaded map's
        clouds); ``KeyError`` if absent."""
        with self._mutex:
            return self._get(int(keyframe_id))

    def save_map(self, database_path: str | os.PathLike[str], map_id: str, keys: list[int], voxel_size: float) -> dict[str, Any]:
        """Write the clouds of the keyframes ``keys`` beside the map file (:class:`MapClouds`):
        the ones a later localisation checks its candidates against; returns the binding the
        map file records. The loaded map's clouds (``archive``) are reused, not copied."""
        with self._mutex:
            binding = MapClouds.save(database_path, map_id, keys, self._get, voxel_size, self.archive)
            self.archive = MapClouds.open(database_path, map_id, binding)
            return binding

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
            if self.journal is None:
                path.unlink(missing_ok=True)
            self._memory[key] = pts
            self._spill()
        return pts

    def close(self) -> None:
        """Drop every cloud and remove the spill folder."""
        self._memory.clear()
        self._on_disk.clear()
        if self._folder is not None and self.journal is None:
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

    def _write(self, key: int, pts: np.ndarray) -> Path:
        folder = self._spill_folder()
        path = folder / f"keyframe_{key}.npy"
        tmp = folder / f".keyframe_{key}.npy{_TMP_MARK}{os.getpid()}"
        try:
            with open(tmp, "wb") as fh:
                np.save(fh, pts)
            os.replace(tmp, path)
        except OSError as err:
            tmp.unlink(missing_ok=True)
            raise CloudStoreError(f"cannot write the cloud of keyframe {key} to {folder}: {err}") from err
        return path

    def _spill(self) -> None:
        while len(self._memory) > self.max_in_memory:
            key, pts = self._memory.popitem(last=False)
            if self.max_on_disk == 0:
                self.evicted += 1
                if self.journal is not None:
                    (self.journal / f"keyframe_{key}.npy").unlink(missing_ok=True)
                continue
            # a journal holds every cloud already; a plain store writes it now
            self._on_disk[key] = self.journal / f"keyframe_{key}.npy" if self.journal is not None else self._write(key, pts)
            while len(self._on_disk) > self.max_on_disk:
                _, old = self._on_disk.popitem(last=False)
                old.unlink(missing_ok=True)
                self.evicted += 1

    def _spill_folder(self) -> Path:
        if self._folder is None:
            self._folder, self._lock_file = make_locked_folder(self.cache_root)
        return self._folder


# --------------------------------------------------------------------------- map clouds

MAP_CLOUDS_FORMAT = "mptf_ros.MapClouds"
MAP_CLOUDS_VERSION = 2
_TMP_MARK = ".tmp-"


class MapError(ValueError):
    """A saved map's keyframe clouds cannot be used with it (one line: which and why)."""


def map_clouds_folder(database_path: str | os.PathLike[str]) -> Path:
    """Where a map's keyframe clouds live: ``<database_path>.clouds/`` beside the map file (a
    symbolic link to the map is followed, so the clouds stay with its target)."""
    path = Path(os.path.realpath(database_path))
    return path.with_name(path.name + ".clouds")


class MapClouds:
    """The downsampled keyframe clouds of a saved map, so matches into it can be verified on
    another day.

    Layout: ``<map>.clouds/<map_id>/keyframe_<id>.npy`` (one per keyframe, never rewritten:
    a keyframe's cloud does not change) and ``manifest-<digest>.json`` (format, version, map
    id, voxel size, the sha256 and point count of every file). The map file records the name
    and sha256 of the one manifest saved with it, so a store of another map (another map id),
    a manifest changed afterwards (even consistently, checksums recomputed) or one left by an
    interrupted save is never used. A save writes the cloud files and the new manifest first
    and the map file last (``PlaceRecognizer.save_database``), then removes what no map file
    refers to any more (:meth:`collect_garbage`): a crash at any instant leaves the previous
    map with its clouds or the new one with its clouds. A cloud file whose bytes do not match
    the manifest is never used (its keyframe cannot be verified).
    """

    def __init__(self, folder: Path, voxel_size: float, entries: dict[int, dict[str, object]], map_id: str) -> None:
        self.folder, self.voxel_size, self.entries, self.map_id = folder, float(voxel_size), entries, map_id

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self.entries

    def __len__(self) -> int:
        return len(self.entries)

    @classmethod
    def open(cls, database_path: str | os.PathLike[str], map_id: str, binding: dict[str, Any] | None) -> MapClouds:
        """The clouds saved with the map at ``database_path`` (its ``map_id`` and the manifest
        ``binding`` its file records); :class:`MapError` with the reason when there are none to
        use."""
        import hashlib
        import json

        if not map_id:
            raise MapError("the map was saved by an older mptf_ros (no map id): its keyframe clouds are not used; "
                           "save it again to keep new keyframes' clouds with it")
        if not binding:
            raise MapError("the map was saved without keyframe clouds (verification.icp was off)")
        folder = map_clouds_folder(database_path) / map_id
        manifest = folder / str(binding.get("manifest", ""))
        try:
            data = manifest.read_bytes()
        except OSError as err:
            raise MapError(f"its keyframe clouds are missing ({manifest}: {err.strerror or err})") from err
        if hashlib.sha256(data).hexdigest() != binding.get("sha256"):
            raise MapError(f"its keyframe clouds ({manifest}) were changed after the map was saved: not used")
        try:
            head = json.loads(data)
        except ValueError as err:
            raise MapError(f"{manifest} is not JSON: {err}") from err
        if not isinstance(head, dict) or head.get("format") != MAP_CLOUDS_FORMAT:
            raise MapError(f"{manifest} is not an mptf_ros map clouds manifest")
        if head.get("format_version") != MAP_CLOUDS_VERSION or head.get("map_id") != map_id:
            raise MapError(f"{manifest} is of format {head.get('format_version')!r} or another map: not used")
        entries = {int(k): dict(v) for k, v in dict(head.get("clouds", {})).items()}
        return cls(folder, float(head.get("voxel_size", 0.0)), entries, map_id)

    def path(self, keyframe_id: int) -> Path:
        return self.folder / f"keyframe_{int(keyframe_id)}.npy"

    def get(self, keyframe_id: int) -> np.ndarray:
        """The cloud of a map keyframe; ``KeyError`` if absent, ``CloudStoreError`` if its file
        does not match the manifest."""
        import hashlib
        import io

        entry = self.entries[int(keyframe_id)]
        path = self.path(keyframe_id)
        try:
            data = path.read_bytes()
        except OSError as err:
            raise CloudStoreError(f"map cloud of keyframe {keyframe_id} unreadable: {err}") from err
        if hashlib.sha256(data).hexdigest() != entry.get("sha256"):
            raise CloudStoreError(f"map cloud of keyframe {keyframe_id} ({path}) does not match its checksum")
        pts = np.load(io.BytesIO(data))
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) != int(entry.get("points", -1)):  # type: ignore[call-overload]
            raise CloudStoreError(f"map cloud of keyframe {keyframe_id} has shape {pts.shape}, not its manifest's")
        return pts.astype(np.float32, copy=False)

    @staticmethod
    def save(database_path: str | os.PathLike[str], map_id: str, keys: list[int], load: Any, voxel_size: float,
             previous: MapClouds | None = None) -> dict[str, Any]:
        """Write the clouds of the map ``map_id`` saved at ``database_path``: of the keyframe
        ``keys``, those ``previous`` (this map's clouds as loaded or last saved) does not hold
        are read with ``load(key)`` (``KeyError`` or ``CloudStoreError``: that keyframe has no
        cloud) and written, each atomically; then a new manifest. Returns the binding the map
        file records (``manifest``, ``sha256``, ``keyframes``). Nothing is removed here."""
        import hashlib
        import io
        import json

        if not map_id:
            raise CloudStoreError("a map's clouds need its map id (the database's map_id is empty)")
        folder = map_clouds_folder(database_path) / map_id
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise CloudStoreError(f"cannot make the map's cloud folder {folder}: {err}") from err
        remove_stale_temps(folder)
        known = previous.entries if previous is not None and previous.map_id == map_id else {}
        entries: dict[int, dict[str, object]] = {}
        for key in sorted({int(k) for k in keys}):
            target = folder / f"keyframe_{key}.npy"
            if key in known and target.is_file():
                entries[key] = known[key]
                continue
            try:
                pts = load(key)
            except (KeyError, CloudStoreError):
                continue  # never stored, evicted, or a corrupt cloud of a loaded map: not verifiable
            buf = io.BytesIO()
            np.save(buf, np.ascontiguousarray(pts, dtype=np.float32))
            data = buf.getvalue()
            _write_atomic(target, data)
            entries[key] = {"sha256": hashlib.sha256(data).hexdigest(), "points": int(len(pts))}
        head = {"format": MAP_CLOUDS_FORMAT, "format_version": MAP_CLOUDS_VERSION, "map_id": map_id,
                "voxel_size": float(voxel_size), "clouds": {str(k): v for k, v in sorted(entries.items())}}
        data = json.dumps(head, sort_keys=True).encode()
        digest = hashlib.sha256(data).hexdigest()
        name = f"manifest-{digest[:16]}.json"
        _write_atomic(folder / name, data)
        _fsync_dir(folder)
        return {"manifest": name, "sha256": digest, "keyframes": len(entries)}

    @staticmethod
    def collect_garbage(database_path: str | os.PathLike[str], map_id: str, binding: dict[str, Any] | None) -> int:
        """After the map file was saved: remove the clouds of other maps, manifests other than
        ``binding``'s, cloud files it does not list and leftovers of interrupted saves; returns
        how many entries were removed. Only the map's writer (who holds its lock) calls it."""
        import json

        root = map_clouds_folder(database_path)
        if not root.is_dir():
            return 0
        removed = 0
        keep_files: set[str] = set()
        folder = root / map_id
        if binding:
            keep_files.add(str(binding["manifest"]))
            try:
                head = json.loads((folder / str(binding["manifest"])).read_bytes())
                keep_files |= {f"keyframe_{int(k)}.npy" for k in head.get("clouds", {})}
            except (OSError, ValueError):
                return 0  # the manifest just saved cannot be read: remove nothing
        for child in root.iterdir():
            try:
                if child.name == map_id and child.is_dir() and not child.is_symlink():
                    for f in child.iterdir():
                        if f.name not in keep_files and not _in_use_temp(f):
                            f.unlink()
                            removed += 1
                elif child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)  # another map's clouds (the map file was replaced)
                    removed += 1
                else:
                    child.unlink()  # the layout of an older version, or a stray file
                    removed += 1
            except OSError:
                continue
        return removed


def _write_atomic(target: Path, data: bytes) -> None:
    tmp = target.with_name(f".{target.name}{_TMP_MARK}{os.getpid()}-{os.urandom(3).hex()}")
    try:
        with open(tmp, "xb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise CloudStoreError(f"cannot write {target}: {err}") from err


def _in_use_temp(path: Path) -> bool:
    """A temporary file of a save that is still running (its process is alive)."""
    if _TMP_MARK not in path.name:
        return False
    try:
        pid = int(path.name.split(_TMP_MARK, 1)[1].split("-", 1)[0])
    except ValueError:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(folder: Path) -> int:
    """Delete the temporary files of interrupted saves in ``folder`` (their process is gone)."""
    removed = 0
    if not folder.is_dir():
        return 0
    for f in folder.iterdir():
        if _TMP_MARK in f.name and not _in_use_temp(f):
            f.unlink(missing_ok=True)
            removed += 1
    return removed


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
