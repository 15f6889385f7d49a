"""``DescriptorDatabase``: the store, the FAISS index and the exact search behind one object.

A query excludes the entries newer than ``exclude_recent_s`` before the query stamp and the last
``exclude_recent_frames`` entries (``store.py``), then searches exactly (``exact.py``; every
flat index, and an approximate one while few rows are allowed) or through the IVF lists or
HNSW graph (``indexes.py``). ``save``/``load`` use the file format of ``fileformat.py``.
"""

from __future__ import annotations

import math
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.database import fileformat
from mptf_ros.database.exact import ExactSearch
from mptf_ros.database.fileformat import DatabaseError
from mptf_ros.database.indexes import INDEX_TYPES, VectorIndex, threads
from mptf_ros.database.store import EntryStore

__all__ = ["DescriptorDatabase", "Match", "open_database", "sensor_note", "clouds_sensor"]


@dataclass(frozen=True)
class Match:
    """One query result. ``distance`` is the L2 distance between descriptors (not squared);
    ``row`` is the entry's row in the database (insertion order)."""

    keyframe_id: int
    stamp_s: float
    distance: float
    pose: np.ndarray | None
    signature: np.ndarray | None
    row: int


def _check_settings(
    dim: int, index: str, exclude_recent_s: float, exclude_recent_frames: int,
    nlist: int | None, nprobe: int, hnsw_m: int, ef_search: int,
) -> None:
    """ValueError naming the first constructor argument out of range."""
    if int(dim) <= 0:
        raise ValueError(f"dim must be positive, got {dim}")
    if index not in INDEX_TYPES:
        raise ValueError(f"index must be one of {INDEX_TYPES}, got {index!r}")
    if not (math.isfinite(exclude_recent_s) and exclude_recent_s >= 0):
        raise ValueError(f"exclude_recent_s must be a finite number >= 0, got {exclude_recent_s}")
    if exclude_recent_frames < 0:
        raise ValueError(f"exclude_recent_frames must be >= 0, got {exclude_recent_frames}")
    if nlist is not None and nlist < 1:
        raise ValueError(f"nlist must be >= 1 or None, got {nlist}")
    if nprobe < 1 or hnsw_m < 2 or ef_search < 1:
        raise ValueError(f"need nprobe >= 1, hnsw_m >= 2, ef_search >= 1; got {nprobe}, {hnsw_m}, {ef_search}")


def _checked_batch(dim: int, descriptors: np.ndarray, stamps_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Descriptors as contiguous float32 (n, dim) and stamps as float64 (n,); ValueError else."""
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"descriptors must have shape (n, {dim}), got {x.shape}")
    n = len(x)
    st = np.asarray(stamps_s, dtype=np.float64).reshape(-1)
    if st.shape != (n,):
        raise ValueError(f"need one stamp per descriptor: {n} descriptors, {st.size} stamps")
    if not np.isfinite(x).all():
        raise ValueError("descriptors contain NaN or inf")
    if not np.isfinite(st).all():
        raise ValueError("stamps must be finite seconds")
    return x, st


def _checked_query(dim: int, descriptor: np.ndarray, stamp_s: float, k: int) -> np.ndarray:
    """The query descriptor as float32 (dim,); ValueError for a bad descriptor, stamp or k."""
    q = np.asarray(descriptor, dtype=np.float32).reshape(-1)
    if q.shape != (dim,):
        raise ValueError(f"descriptor must have shape ({dim},), got {np.shape(descriptor)}")
    if not np.isfinite(q).all():
        raise ValueError("query descriptor contains NaN or inf")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if not math.isfinite(stamp_s):
        raise ValueError(f"stamp_s must be finite, got {stamp_s}")
    return q


def _delegate(part: str, name: str, doc: str, writable: bool = False) -> property:
    """An attribute of the database that lives in one of its parts (``_index``, ``_store``)."""

    def get(self: DescriptorDatabase) -> Any:
        return getattr(getattr(self, part), name)

    def set_(self: DescriptorDatabase, value: Any) -> None:
        setattr(getattr(self, part), name, value)

    return property(get, set_ if writable else None, doc=doc)


def _matches(store: EntryStore, dist2: np.ndarray, rows: np.ndarray, k: int, max_distance: float | None) -> list[Match]:
    """The first ``k`` search results within ``max_distance`` as Matches (L2, not squared)."""
    out: list[Match] = []
    for d2, r in zip(dist2, rows, strict=True):
        dist = math.sqrt(max(float(d2), 0.0))
        if max_distance is not None and dist > max_distance:
            break
        r = int(r)
        out.append(Match(int(store.ids.data[r]), float(store.stamps.data[r]), dist, store.pose_at(r), store.signature_at(r), r))
        if len(out) == k:
            break
    return out


class DescriptorDatabase:
    """Descriptors of keyframes with their ids, stamps, optional poses and yaw signatures.

    Args:
        dim: descriptor length.
        index: FAISS index type: ``flat`` (exact), ``ivf`` or ``hnsw``.
        exclude_recent_s: a query ignores entries newer than this many seconds before its stamp.
        exclude_recent_frames: a query ignores the last this many entries.
        model_sha256: hash of the model file that made the descriptors (saved and checked).
        descriptor: name of the descriptor that made them (``mptf`` or ``scan_context``).
        sensor: name of the sensor preset.
        nlist: IVF lists; None: ``4 * sqrt(N)`` chosen when training, retrained as N grows 4x.
        nprobe: IVF lists visited per query.
        hnsw_m: HNSW graph degree.
        ef_search: HNSW search breadth.
        exact_stages: search a flat index through the first stages of ``exact.py`` (the
            results are the same; False runs the plain FAISS scan alone).
        map_id: the map's identity (a new random one by default), saved with the file and
            with the keyframe clouds beside it, so a cloud store of another map is never used.
    """

    nlist = _delegate("_index", "nlist", "IVF lists (None: chosen from N when training).", writable=True)
    nprobe = _delegate("_index", "nprobe", "IVF lists visited per query.", writable=True)
    hnsw_m = _delegate("_index", "hnsw_m", "HNSW graph degree.", writable=True)
    ef_search = _delegate("_index", "ef_search", "HNSW search breadth.", writable=True)
    trained = _delegate("_index", "trained", "True once the IVF is trained (an ``ivf`` database searches exactly until then).")
    current_nlist = _delegate("_index", "current_nlist", "Lists of the trained IVF (0 while untrained or not IVF).")
    next_keyframe_id = _delegate("_store", "next_keyframe_id", "The id the next entry gets when none is given.", writable=True)
    signature_len = _delegate("_store", "signature_len", "Length of the yaw signatures, None until one was added.")

    def __init__(
        self,
        dim: int,
        index: str = "flat",
        exclude_recent_s: float = 30.0,
        exclude_recent_frames: int = 50,
        model_sha256: str = "",
        descriptor: str = "mptf",
        sensor: str = "",
        nlist: int | None = None,
        nprobe: int = 32,
        hnsw_m: int = 32,
        ef_search: int = 128,
        *,
        exact_stages: bool = True,
        map_id: str | None = None,
    ) -> None:
        _check_settings(dim, index, exclude_recent_s, exclude_recent_frames, nlist, nprobe, hnsw_m, ef_search)
        self.dim = int(dim)
        self.index_type = index
        self.exclude_recent_s = float(exclude_recent_s)
        self.exclude_recent_frames = int(exclude_recent_frames)
        self.model_sha256 = str(model_sha256)
        self.descriptor_name = str(descriptor)
        self.sensor = str(sensor)
        #: identity of the map; "" for a file saved before maps had one
        self.map_id = uuid.uuid4().hex if map_id is None else str(map_id)
        #: the keyframe clouds saved with this map (``save(clouds=...)``, read back by ``load``):
        #: ``{"manifest": file name, "sha256": of the manifest, "keyframes": count}``, or None
        self.clouds: dict[str, Any] | None = None
        self._store = EntryStore()
        self._index = VectorIndex(self.dim, index, nlist, int(nprobe), int(hnsw_m), int(ef_search))
        self._exact_stages = bool(exact_stages)
        self._exact = ExactSearch(self.dim, staged=self._exact_stages and index == "flat")
        self._file = fileformat.FileIdentity()  # last file written or read
        #: Up to this many allowed rows an approximate index is searched exactly (cheap, and a
        #: filtered graph or list search could miss the few rows left early in a drive).
        self.exact_below = 4096

    @property
    def exact_stages(self) -> bool:
        """Whether a flat index is searched through the first stages (set at construction)."""
        return self._exact_stages

    def train_ivf(self, nlist: int | None = None, seed: int = 1234) -> None:
        """Build the IVF now from all entries (see ``VectorIndex.train_ivf``)."""
        self._index.train_ivf(nlist, seed)

    # ----------------------------------------------------------------------------- adding
    def __len__(self) -> int:
        return len(self._store)

    @property
    def keyframe_ids(self) -> np.ndarray:
        """Keyframe ids in row order (a copy)."""
        return self._store.ids.data.copy()

    @property
    def stamps(self) -> np.ndarray:
        """Stamps (s) in row order (a copy)."""
        return self._store.stamps.data.copy()

    def add(
        self,
        descriptor: np.ndarray,
        stamp_s: float,
        keyframe_id: int | None = None,
        pose: np.ndarray | None = None,
        signature: np.ndarray | None = None,
    ) -> int:
        """Insert one keyframe; returns its keyframe id (the next free id when None)."""
        d = np.asarray(descriptor, dtype=np.float32)
        if d.shape != (self.dim,):
            raise ValueError(f"descriptor must have shape ({self.dim},), got {d.shape}")
        ids = None if keyframe_id is None else [keyframe_id]
        poses = None if pose is None else np.asarray(pose)[None]
        sigs = None if signature is None else np.asarray(signature)[None]
        return int(self.add_batch(d[None], np.array([stamp_s], dtype=np.float64), ids, poses, sigs)[0])

    def add_batch(
        self,
        descriptors: np.ndarray,
        stamps_s: np.ndarray,
        keyframe_ids: Any = None,
        poses: np.ndarray | None = None,
        signatures: np.ndarray | None = None,
    ) -> np.ndarray:
        """Insert many keyframes in row order (bulk loading for maps and benchmarks); returns ids."""
        x, st = _checked_batch(self.dim, descriptors, stamps_s)
        n = len(x)
        store = self._store
        ids = store.check_ids(n, keyframe_ids)
        pose_rows = store.check_poses(n, poses)
        sig_rows = store.check_signatures(n, signatures)
        # All checks passed: commit.
        if n == 0:
            return ids
        store.note_stamps(st)
        with threads(n):
            self._add_vectors(x)
        store.append(ids, st, pose_rows, sig_rows, signatures is not None)
        self._index.maybe_train()
        return ids

    def _add_vectors(self, x: np.ndarray) -> None:
        self._index.add(x)
        if self._exact.staged:
            self._exact.add(x, self._index.stored_vectors())

    # ----------------------------------------------------------------------------- accessors
    def row(self, keyframe_id: int) -> int:
        """Row of a keyframe id; KeyError when absent."""
        return self._store.row(keyframe_id)

    def descriptor(self, keyframe_id: int) -> np.ndarray:
        """Descriptor of a keyframe id (float32, a copy)."""
        return self.descriptor_at(self.row(keyframe_id))

    def descriptor_at(self, row: int) -> np.ndarray:
        """Descriptor of a row (float32, a copy)."""
        if not 0 <= row < len(self):
            raise IndexError(f"row {row} out of range for {len(self)} entries")
        return self._index.vector(row)

    def match_near(self, descriptor: np.ndarray, xy: np.ndarray, radius: float) -> Match | None:
        """The entry whose pose lies nearest the horizontal position ``xy`` within ``radius``
        metres, as a :class:`Match` at its L2 distance from ``descriptor``; None when no entry
        with a pose is that close."""
        poses = self._store.poses
        if poses is None or len(self) == 0:
            return None
        q = _checked_query(self.dim, descriptor, 0.0, 1)
        pos = poses.data[: len(self), [3, 7]]
        d = np.hypot(pos[:, 0] - float(xy[0]), pos[:, 1] - float(xy[1]))
        d[~np.isfinite(d)] = np.inf
        r = int(np.argmin(d))
        if not d[r] <= radius:
            return None
        dist = float(np.linalg.norm(self.descriptor_at(r).astype(np.float64) - q.astype(np.float64)))
        store = self._store
        return Match(int(store.ids.data[r]), float(store.stamps.data[r]), dist, store.pose_at(r), store.signature_at(r), r)

    def descriptors(self) -> np.ndarray:
        """All descriptors in row order, (N, dim) float32 (a copy)."""
        return self._index.vectors()

    def signature(self, keyframe_id: int) -> np.ndarray | None:
        """Yaw signature of a keyframe id (uint8 copy), None when it has none."""
        return self._store.signature_at(self.row(keyframe_id))

    def pose(self, keyframe_id: int) -> np.ndarray | None:
        """Pose (4x4 float64) of a keyframe id, None when it has none."""
        return self._store.pose_at(self.row(keyframe_id))

    def stamp(self, keyframe_id: int) -> float:
        """Stamp (s) of a keyframe id."""
        return float(self._store.stamps.data[self.row(keyframe_id)])

    # ----------------------------------------------------------------------------- query
    def allowed_rows(self, stamp_s: float) -> int | np.ndarray:
        """Rows a query at ``stamp_s`` may return: a row count (a prefix) while stamps never
        decreased, else a boolean mask."""
        return self._store.allowed_rows(stamp_s, self.exclude_recent_s, self.exclude_recent_frames)

    def query(
        self,
        descriptor: np.ndarray,
        stamp_s: float,
        k: int = 5,
        max_distance: float | None = None,
        candidates: int | None = None,
        exclude: bool = True,
    ) -> list[Match]:
        """The ``k`` nearest entries, nearest first, outside the exclusion windows.

        ``candidates``: neighbours fetched from the index (>= k) before ``max_distance`` is
        applied; a wider search for the approximate indexes. ``exclude=False`` ignores the
        exclusion windows (localisation against a map of another session whose clock may
        overlap the query's).
        """
        q = _checked_query(self.dim, descriptor, stamp_s, k)
        allowed: int | np.ndarray = len(self) if not exclude else self.allowed_rows(stamp_s)
        count = int(allowed) if isinstance(allowed, int) else int(allowed.sum())
        fetch = min(max(k, candidates or 0), count)
        if fetch == 0:
            return []
        with threads(1):
            dist2, rows = self._search(q, fetch, allowed, count)
        return _matches(self._store, dist2, rows, k, max_distance)

    def _search(self, q: np.ndarray, fetch: int, allowed: int | np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Squared distances and rows of the ``fetch`` nearest allowed entries.

        Approximate indexes fall back to an exact search when few rows are allowed (early in a
        drive) or when the filtered graph returned fewer than ``fetch``."""
        flat = self._index.flat_storage()
        if flat is not None and (self.index_type != "hnsw" or count <= self.exact_below):
            return self._exact.search(flat, q, fetch, allowed)
        found = self._index.approximate_search(q, fetch, allowed, count, self.exact_below)
        return found if found is not None else self._exact.search(flat, q, fetch, allowed)

    # ----------------------------------------------------------------------------- copies and sizes
    def with_index(self, index: str) -> DescriptorDatabase:
        """A copy of this database's entries in an index of another type."""
        out = DescriptorDatabase(
            self.dim, index, self.exclude_recent_s, self.exclude_recent_frames, self.model_sha256, self.descriptor_name,
            self.sensor, self.nlist, self.nprobe, self.hnsw_m, self.ef_search, exact_stages=self.exact_stages,
            map_id=self.map_id,
        )
        out.clouds = self.clouds
        n = len(self)
        if n:
            with threads(n):
                out._add_vectors(self.descriptors())
            out._store = self._store.copy()
            out._index.maybe_train()
        out.next_keyframe_id = self.next_keyframe_id
        return out

    def bytes_per_entry(self) -> dict[str, float]:
        """Memory per entry by part (descriptor storage, index overhead, metadata) and in all."""
        parts = {
            "descriptor": 4.0 * self.dim,
            "index": self._exact.bytes_per_entry() + self._index.overhead_bytes(),
            "metadata": self._store.bytes_per_entry(),
        }
        parts["total"] = sum(parts.values())
        return parts

    # ----------------------------------------------------------------------------- files
    def save(self, path: str | os.PathLike[str], overwrite: bool = False, clouds: dict[str, Any] | None = None) -> None:
        """Write the database atomically to ``path`` (temp file in the same folder, fsync, rename).

        An existing file is replaced only when it is a valid database of the same model,
        descriptor and dim (or the file this object last saved or loaded), unless ``overwrite``.
        ``clouds``: the keyframe clouds just saved beside it (their manifest, see
        ``verification.cloud_store.MapClouds``), recorded in the file so that only that exact
        cloud store is used with it; None: the map has no clouds.
        """
        target = fileformat.prepare_target(Path(path), overwrite, self._file, self.model_sha256, self.descriptor_name, self.dim)
        fields = {
            "model_sha256": self.model_sha256,
            "descriptor": self.descriptor_name,
            "sensor": self.sensor,
            "dim": self.dim,
            "exclude_recent_s": self.exclude_recent_s,
            "exclude_recent_frames": self.exclude_recent_frames,
            "map_id": self.map_id,
            "clouds": clouds,
            **self._store.header_fields(),
            **self._index.header_fields(),
        }
        fileformat.write_atomic(target, fields, {**self._store.file_arrays(), **self._index.file_arrays()})
        self._file.remember(target)
        self.clouds = clouds

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        expected_model_sha256: str | None = None,
        expected_descriptor: str | None = None,
        expected_dim: int | None = None,
        exclude_recent_s: float | None = None,
        exclude_recent_frames: int | None = None,
        *,
        exact_stages: bool = True,
    ) -> DescriptorDatabase:
        """Read a database written by ``save``; never modifies the file.

        Raises DatabaseError for a missing, truncated or corrupt file, an unknown format
        version, or a file made by another model (sha256), descriptor or dim. The exclusion
        windows saved in the file can be overridden.
        """
        path = Path(path)
        header, payload = fileformat.check_file(path, expected_model_sha256, expected_descriptor, expected_dim, True)
        try:
            db = _from_file(cls, header, payload, exact_stages)
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise DatabaseError(f"{path} is not a usable database: {err}") from err
        if exclude_recent_s is not None:
            db.exclude_recent_s = float(exclude_recent_s)
        if exclude_recent_frames is not None:
            db.exclude_recent_frames = int(exclude_recent_frames)
        db._file.remember(path)
        return db


def _from_file(cls: type[DescriptorDatabase], h: dict[str, Any], payload: bytes, exact_stages: bool) -> DescriptorDatabase:
    """The database a checked file's header and payload describe (KeyError, TypeError or
    ValueError where they do not fit together)."""
    db = cls(
        dim=int(h["dim"]), index=h["index"], exclude_recent_s=float(h["exclude_recent_s"]),
        exclude_recent_frames=int(h["exclude_recent_frames"]), model_sha256=h["model_sha256"],
        descriptor=h["descriptor"], sensor=h["sensor"], nlist=h["nlist"], nprobe=int(h["nprobe"]),
        hnsw_m=int(h["hnsw_m"]), ef_search=int(h["ef_search"]), exact_stages=exact_stages,
        map_id=str(h.get("map_id", "")),  # version 1 files have none
    )
    clouds = h.get("clouds")
    db.clouds = dict(clouds) if isinstance(clouds, dict) else None
    arrays = fileformat.decode_arrays(h, payload)
    n = int(h["count"])
    ids, stamps = arrays["keyframe_ids"], arrays["stamps"]
    if ids.shape != (n,) or stamps.shape != (n,):
        raise ValueError(f"keyframe_ids/stamps shapes {ids.shape}/{stamps.shape} do not match count {n}")
    if "faiss_index" in arrays:
        db._index.restore(arrays["faiss_index"], n, h["trained_at"] if h["index"] == "ivf" else 0)
    else:
        x = arrays["descriptors"]
        if x.shape != (n, db.dim):
            raise ValueError(f"descriptors shape {x.shape} does not match ({n}, {db.dim})")
        if n:
            db._add_vectors(np.ascontiguousarray(x))
    db._store.restore(arrays, n, h["signature_len"] if "signatures" in arrays else None, h["next_keyframe_id"])
    return db


def clouds_sensor(descriptor: Any) -> str | None:
    """The preset name of the clouds a descriptor describes: its ``input_sensor`` once told
    (``mptf``), else its ``sensor`` (``scan_context``); None while an ``mptf`` descriptor waits
    for the first clouds."""
    told = getattr(descriptor, "input_sensor", False)
    if told is False:  # no such attribute: the descriptor's sensor is the clouds' preset
        return str(descriptor.sensor.name)
    return None if told is None else str(told.name)


def sensor_note(db: DescriptorDatabase, sensor: str | None, path: Any = None) -> str | None:
    """One line when a loaded map was made with another sensor than ``sensor`` (None when the
    same, or unknown). Not a refusal: the map and the clouds share the model (its sha256 is
    checked when the map is loaded), which describes every sensor it serves in one grid."""
    if not sensor or not db.sensor or db.sensor == sensor:
        return None
    where = f"{path}: " if path else ""
    same = "the same model" if db.descriptor_name == "mptf" else f"{db.descriptor_name}"
    return (f"{where}the map was made with sensor {db.sensor}, these clouds come from {sensor}: "
            f"{same} describes both, so the map serves them")


def open_database(cfg: Any, descriptor: Any, log: Any = None) -> DescriptorDatabase:
    """The database a ``RecognizerConfig`` asks for: loaded from ``database_path`` when that
    file exists (checked against the descriptor's model, name and dim, never its sensor: a map
    made with one LiDAR serves another with the same model, :func:`sensor_note` says so in
    one line), else a new one that records the clouds' sensor.

    The config applies to a loaded map: its exclusion windows replace the file's, and a map
    saved with another ``index`` is rebuilt into the configured one (its next save writes
    that). ``log(line)`` hears about each such change.
    """
    say = log or (lambda line: None)
    path = Path(cfg.database_path) if cfg.database_path else None
    sensor = clouds_sensor(descriptor)
    if path is None or not path.exists():  # a dangling link: a new map, saved to its target
        return DescriptorDatabase(
            descriptor.dim, index=cfg.index, exclude_recent_s=cfg.exclude_recent_s,
            exclude_recent_frames=cfg.exclude_recent_frames, model_sha256=descriptor.model_sha256,
            descriptor=descriptor.name, sensor=sensor or "",
        )
    db = DescriptorDatabase.load(path, expected_model_sha256=descriptor.model_sha256,
                                 expected_descriptor=descriptor.name, expected_dim=descriptor.dim)
    note = sensor_note(db, sensor, path)
    if note:
        say(note)
    for name in ("exclude_recent_s", "exclude_recent_frames"):
        saved, wanted = getattr(db, name), getattr(cfg, name)
        if saved != wanted:
            say(f"{path}: {name} {wanted} from the config replaces the map's {saved}")
            setattr(db, name, type(saved)(wanted))
    if db.index_type != cfg.index:
        say(f"{path}: rebuilding the map's {db.index_type} index as {cfg.index} (the config's index)")
        db = db.with_index(cfg.index)
    return db
