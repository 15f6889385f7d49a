"""FAISS-backed database of place descriptors with exclusion windows and safe persistence (SPEC 5).

Rows are kept in insertion order. A query excludes the entries newer than ``exclude_recent_s``
before the query stamp and the last ``exclude_recent_frames`` entries; while stamps never
decrease (one drive, or drives appended in time order) that exclusion is a suffix of rows, found
by bisection and handed to FAISS as an ``IDSelectorRange``, so no filtering happens in Python.

Index types: ``flat`` (exact, the default), ``ivf`` (``IndexIVFFlat`` with an exact quantiser;
exact flat search until it has ``40 * nlist`` entries, then it trains itself) and ``hnsw``
(``IndexHNSWFlat``). The descriptors live only inside the FAISS index (no second copy), and the
metadata in compact numpy columns: keyframe id (int64), stamp (float64), pose (3x4 float64, only
once a pose was given), yaw signature (uint8, fixed length, only once a signature was given).

File format (``save``/``load``), one file::

    b"MPTFDB\\r\\n"  | uint64 LE header length | sha256(header) (32 bytes) | JSON header | payload

The JSON header names the format version, the model sha256, descriptor, sensor, dim, index type
and the payload arrays (name, dtype, shape, offset); the payload is the raw arrays back to back
plus the FAISS index in FAISS's own serialisation, and its sha256 is in the header. No pickle.
``save`` writes a temporary file in the same folder, fsyncs it and renames it over the target,
so a crash leaves either the old or the new file; it refuses to replace a file that is not a
valid database of the same model, descriptor and dim. ``load`` only reads.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import stat
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import faiss

__all__ = [
    "DescriptorDatabase",
    "DatabaseError",
    "Match",
    "FORMAT_VERSION",
    "INDEX_TYPES",
    "read_header",
    "sha256_file",
    "open_database",
]

#: Version of the file layout written by ``save``; ``load`` refuses newer versions.
FORMAT_VERSION = 1
#: Index types accepted by ``DescriptorDatabase(index=...)``.
INDEX_TYPES = ("flat", "ivf", "hnsw")

_MAGIC = b"MPTFDB\r\n"
_PREFIX = struct.Struct("<8sQ32s")  # magic, header length, sha256 of the header
_MAX_HEADER = 16 * 1024 * 1024
_TMP_RE = r"^\.{name}\.tmp-(\d+)-[0-9a-f]+$"


class DatabaseError(ValueError):
    """A database file that cannot be used: missing, corrupt, other version, model or shape."""


@dataclass(frozen=True)
class Match:
    """One query result. ``distance`` is the L2 distance between descriptors (not squared)."""

    keyframe_id: int
    stamp_s: float
    distance: float
    pose: np.ndarray | None
    signature: np.ndarray | None
    index: int


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks (the model hash stored with the descriptors)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _faiss() -> Any:
    import faiss

    return faiss


@contextmanager
def _threads(n_items: int) -> Iterator[None]:
    """One OpenMP thread for small jobs: FAISS's thread start-up costs more than a
    single-vector add or query (1.4 ms against 0.03 ms for an IVF add on 2 busy cores)."""
    faiss = _faiss()
    if n_items >= 1024:
        yield
        return
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


class _Stage:
    """A first stage of exact search: it answers a query with a proof or declines (None), and
    is skipped while it answers under a quarter of the recent queries."""

    def __init__(self) -> None:
        #: Share of recent searches this stage answered (an exponential moving average).
        self.success = 1.0
        self.searches = 0

    def _record(self, answered: bool) -> None:
        self.success = 0.9 * self.success + 0.1 * answered

    def worth_trying(self) -> bool:
        """Whether to search this stage now: while it answers at least a quarter of the recent
        searches, and every 16th time regardless (the data may have changed)."""
        self.searches += 1
        return self.success >= 0.25 or self.searches % 16 == 0


#: The ball stage: about this many rows per cluster, at most BALL_MAX_LISTS clusters, fitted
#: with the principal axes (PRINCIPAL_FIT_AT entries, again at every 4x growth) up to
#: BALL_REFIT_UP_TO entries (a refit assigns every row); later rows join the nearest cluster.
BALL_ROWS_PER_LIST = 40  # FAISS's k-means wants at least 39 points per centroid
BALL_MAX_LISTS = 256
BALL_REFIT_UP_TO = 1 << 18
BALL_FIRST = 2  # nearest clusters whose rows give the first bound


class _BallPartition(_Stage):
    """k-means clusters of a flat index's rows, each with a radius that bounds its rows.

    By the triangle inequality no row of cluster i is nearer to q than ``|q - c_i| - r_i``.
    The two nearest clusters' rows give tau >= the true ``fetch``-th distance; the clusters whose
    bound is within tau hold every answer and are re-ranked exactly. Where places are visited
    again and again (clusters much tighter than their gaps) a query reads a few percent of
    the rows; where the bound keeps more than a quarter of them the stage declines.
    """

    def __init__(self, x: np.ndarray, seed: int = 0) -> None:
        super().__init__()
        faiss = _faiss()
        n, d = x.shape
        lists = int(np.clip(n // BALL_ROWS_PER_LIST, 1, BALL_MAX_LISTS))
        kmeans = faiss.Kmeans(d, lists, niter=10, seed=seed, max_points_per_centroid=64, verbose=False)
        kmeans.train(np.ascontiguousarray(x, dtype=np.float32))
        self.centroids = np.ascontiguousarray(kmeans.centroids, dtype=np.float32)
        self.radius = np.zeros(lists, np.float32)
        self.members = [_Column((), np.int32) for _ in range(lists)]
        self.rows_of = [c.data for c in self.members]  # views, renewed when a cluster grows
        self.sizes = np.zeros(lists, np.int64)
        self.rows = 0
        self.add(x)

    def add(self, x: np.ndarray) -> None:
        """Put the next ``len(x)`` rows into their nearest clusters, widening the radii."""
        if not len(x):
            return
        _, nearest = _faiss().knn(x, self.centroids, 1)
        which = nearest[:, 0]
        diff = x - self.centroids[which]
        # + relative and absolute margins for the float32 round-off of the distance
        reach = np.sqrt(np.einsum("ij,ij->i", diff, diff, dtype=np.float64)) * (1 + 1e-5) + 1e-6
        np.maximum.at(self.radius, which, reach.astype(np.float32))
        order = np.argsort(which, kind="stable")
        bounds = np.searchsorted(which[order], np.arange(len(self.members) + 1))
        for c in np.flatnonzero(np.diff(bounds)):
            self.members[c].extend(self.rows + order[bounds[c] : bounds[c + 1]])
            self.rows_of[c] = self.members[c].data
            self.sizes[c] = self.members[c].n
        self.rows += len(x)

    def search(self, q: np.ndarray, xb: np.ndarray, fetch: int, allowed: int | np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The ``fetch`` nearest allowed rows as an exact search gives them (squared float32
        distances, rows), or None when the clusters cannot narrow the search enough."""
        faiss = _faiss()
        q = np.ascontiguousarray(q, dtype=np.float32)  # swig_ptr reads raw memory
        gap2 = np.empty(len(self.members), np.float32)
        faiss.fvec_L2sqr_ny(faiss.swig_ptr(gap2), faiss.swig_ptr(q), faiss.swig_ptr(self.centroids), q.shape[0], len(gap2))
        # lower bounds on the distance of any row of each cluster (+ float32 round-off margins)
        low = np.sqrt(np.maximum(gap2, 0.0))
        low *= np.float32(1 - 1e-5)
        low -= self.radius
        low -= np.float32(1e-6)

        def allowed_of(rows: np.ndarray) -> np.ndarray:
            return rows[rows < allowed] if isinstance(allowed, int) else rows[allowed[rows]]

        # The nearest few clusters (a query near a cluster's edge has its neighbours in the
        # next one) with at least 4 * fetch rows bound the fetch-th distance.
        first = np.argpartition(gap2, BALL_FIRST - 1)[:BALL_FIRST] if len(gap2) > BALL_FIRST else np.arange(len(gap2))
        if self.sizes[first].sum() < 4 * fetch:
            order = np.argsort(gap2)
            first = order[: np.searchsorted(np.cumsum(self.sizes[order]), 4 * fetch) + 1]
        near = allowed_of(np.concatenate([self.rows_of[c] for c in first]))
        if len(near) < fetch:
            return None
        tau = math.sqrt(float(np.partition(_distances(q, xb, near), fetch - 1)[fetch - 1])) * (1 + 1e-5) + 1e-7
        keep = np.flatnonzero(low <= tau)
        answered = int(self.sizes[keep].sum()) <= self.rows // 4
        self._record(answered)
        if not answered:
            return None
        rows = allowed_of(np.concatenate([self.rows_of[c] for c in keep]))
        d2 = _distances(q, xb, rows)
        if fetch == 1:
            best = np.flatnonzero(d2 == d2.min())
        else:
            best = np.argpartition(d2, fetch - 1)[:fetch] if fetch < len(rows) else np.arange(len(rows))
        if len(best) > 1:
            best = best[np.lexsort((rows[best], d2[best]))[:fetch]]  # nearest first, ties by row as a scan
        return d2[best], rows[best].astype(np.int64)


def _distances(q: np.ndarray, xb: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Squared float32 L2 distances from ``q`` to the rows ``rows`` of ``xb`` (FAISS, no copy)."""
    faiss = _faiss()
    q = np.ascontiguousarray(q, dtype=np.float32)
    ids = np.ascontiguousarray(rows, dtype=np.int64)
    out = np.empty(len(ids), np.float32)
    faiss.fvec_L2sqr_by_idx(faiss.swig_ptr(out), faiss.swig_ptr(q), faiss.swig_ptr(xb), faiss.swig_ptr(ids), q.shape[0], 1, len(ids))
    return out


#: The projected int8 stage: this many principal axes (at most a quarter of the dimensions),
#: fitted once a flat database holds this many entries.
PRINCIPAL_AXES = 64
PRINCIPAL_FIT_AT = 2048


class _Int8Scan(_Stage):
    """int8 codes of a flat index's vectors, or of their projection onto a few principal axes,
    for exact search in stages.

    A scan of the codes (a quarter of the float32 bytes, or less when projected, small enough
    to stay in cache) fetches candidates; their float32 vectors re-rank them exactly. Each
    row's coding error ``|y - code / scale|`` (``y`` the vector or its projection), kept from
    when it was encoded, turns a code distance into a lower bound of the true distance
    (a projection onto orthonormal axes never lengthens a difference). When the bound cannot
    rule out every row left unfetched, ``search`` returns None and the caller goes on to the
    next stage, finally the float32 scan: results always equal a plain exact search.
    """

    HEADROOM = 1.25  # scale headroom above the largest component seen so far
    WIDE = 128  # rows fetched by code distance (more let the bound hold among near duplicates)
    WIDE_PROJECTED = 32  # the projected stage is tried first and skipped while it rarely answers

    def __init__(self, dim: int, basis: np.ndarray | None = None, centre: np.ndarray | None = None, wide: int = WIDE) -> None:
        self.basis = None if basis is None else np.ascontiguousarray(basis, dtype=np.float32)  # (dim, m)
        self.centre = None if centre is None else np.asarray(centre, dtype=np.float32)
        self.dim = dim if basis is None else int(basis.shape[1])
        self.wide = int(wide)
        super().__init__()
        self._reset(1.0)

    def _reset(self, scale: float) -> None:
        self.index = _faiss().IndexScalarQuantizer(self.dim, _faiss().ScalarQuantizer.QT_8bit_direct_signed)
        self.scale = scale
        self.max_error = 0.0
        self.calibrated = False  # the scale was set from data

    def _map(self, x: np.ndarray) -> np.ndarray:
        return x if self.basis is None else (x - self.centre) @ self.basis

    def add(self, x: np.ndarray, everything: np.ndarray) -> None:
        """Encode the new rows ``x``; ``everything`` is all rows after the add, re-encoded at a
        new scale when ``x`` holds a component the codes cannot reach (rarely: the scale only
        ever drops, by at least ``HEADROOM``)."""
        y = self._map(x)
        peak = float(np.abs(y).max()) if y.size else 0.0
        if peak > 0 and (peak * self.scale > 127.0 or not self.calibrated):
            if len(everything) != len(x):  # x is the tail of everything: equal lengths, same rows
                y = self._map(everything)
            self._reset(127.0 / (self.HEADROOM * max(peak, float(np.abs(y).max()))))
            self.calibrated = True
        codes = np.rint(y * np.float32(self.scale))
        if len(y):
            error = np.linalg.norm(y - codes / np.float32(self.scale), axis=1)
            # + round-off of the norm and, for a projection, of the float32 product
            margin = 1e-7 if self.basis is None else 1e-5
            self.max_error = max(self.max_error, float(error.max()) * (1 + 1e-5) + margin)
        self.index.add(codes)

    def search(self, q: np.ndarray, xb: np.ndarray, fetch: int, sel: Any) -> tuple[np.ndarray, np.ndarray] | None:
        """The ``fetch`` nearest rows allowed by ``sel`` as an exact search would give them
        (squared float32 distances, rows), or None when the error bound cannot prove it.

        FAISS compares int8 codes with an int8 query, so the query is rounded here (and its
        rounding error e_q kept); with code distance a_j the true distance is then
        t_j >= a_j - e_q - max_error. The exact distances of the ``fetch`` rows nearest by code
        give tau >= the true fetch-th distance, so only rows whose bound is within tau can
        belong to the answer: those are re-ranked exactly, and the answer is proved when even
        the last fetched row is beyond tau.
        """
        faiss = _faiss()
        wide = max(self.wide, 4 * fetch)
        qy = self._map(q[None]) * np.float32(self.scale)
        q_code = np.clip(np.rint(qy), -127.0, 127.0)  # integers: FAISS's own rounding is exact
        q_error = float(np.linalg.norm(qy - q_code)) * (1 + 1e-5)
        d2_code, rows = self.index.search(q_code, wide, params=faiss.SearchParameters(sel=sel))
        rows = rows[0]
        if rows[-1] < 0:  # fewer allowed rows than fetched: the caller's plain scan is as cheap
            return None
        # Lower bounds on the true distances (relative margins: float32 round-off).
        low = (np.sqrt(np.maximum(d2_code[0], 0.0)) * (1 - 1e-5) - q_error) / self.scale - self.max_error
        first = xb[rows[:fetch]] - q
        tau = math.sqrt(float(np.einsum("ij,ij->i", first, first).max())) * (1 + 1e-5) + 1e-7
        proved = bool(low[-1] > tau)
        self._record(proved)
        if not proved:
            return None
        near = np.sort(rows[low <= tau])
        d2, local = faiss.knn(q[None], xb[near], fetch)
        return d2[0], near[local[0]]

    @classmethod
    def principal(cls, x: np.ndarray, axes: int, sample: int = 4096, seed: int = 0) -> _Int8Scan:
        """A projected stage on the ``axes`` principal axes of (a sample of) ``x``, holding ``x``."""
        rng = np.random.default_rng(seed)
        pick = x if len(x) <= sample else x[np.sort(rng.choice(len(x), sample, replace=False))]
        centre = pick.mean(axis=0, dtype=np.float64)
        _, _, vt = np.linalg.svd(pick - centre, full_matrices=False)
        basis, _ = np.linalg.qr(vt[:axes].T)  # orthonormal to working precision
        stage = cls(x.shape[1], basis, centre, wide=cls.WIDE_PROJECTED)
        stage.add(x, x)
        return stage


class _Column:
    """A growable numpy column (amortised O(1) append) of fixed row shape and dtype."""

    def __init__(self, row_shape: tuple[int, ...], dtype: Any, fill: float = 0) -> None:
        self.row_shape = row_shape
        self.fill = fill
        self.buf = np.full((16, *row_shape), fill, dtype=dtype)
        self.n = 0

    def reserve(self, n: int) -> None:
        if n > len(self.buf):
            cap = max(n, 2 * len(self.buf))
            new = np.full((cap, *self.row_shape), self.fill, dtype=self.buf.dtype)
            new[: self.n] = self.buf[: self.n]
            self.buf = new

    def extend(self, rows: np.ndarray) -> None:
        self.reserve(self.n + len(rows))
        self.buf[self.n : self.n + len(rows)] = rows
        self.n += len(rows)

    def pad_to(self, n: int) -> None:
        """Append fill rows up to length ``n`` (a column created after the first entries)."""
        self.reserve(n)
        self.buf[self.n : n] = self.fill
        self.n = max(self.n, n)

    @property
    def data(self) -> np.ndarray:
        return self.buf[: self.n]


class DescriptorDatabase:
    """Descriptors of keyframes with their ids, stamps, optional poses and yaw signatures.

    Args:
        dim: descriptor length.
        index: ``flat`` (exact), ``ivf`` or ``hnsw``.
        exclude_recent_s: a query ignores entries newer than this many seconds before its stamp.
        exclude_recent_frames: a query ignores the last this many entries.
        model_sha256: hash of the model file that made the descriptors (saved and checked).
        descriptor: name of the back end (``mptf`` or ``scan_context``).
        sensor: name of the sensor preset.
        nlist: IVF lists; None: ``4 * sqrt(N)`` chosen when training, retrained as N grows 4x.
        nprobe: IVF lists visited per query.
        hnsw_m: HNSW graph degree.
        ef_search: HNSW search breadth.
    """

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
    ) -> None:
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
        self.dim = int(dim)
        self.index_type = index
        self.exclude_recent_s = float(exclude_recent_s)
        self.exclude_recent_frames = int(exclude_recent_frames)
        self.model_sha256 = str(model_sha256)
        self.descriptor_name = str(descriptor)
        self.sensor = str(sensor)
        self.nlist = nlist
        self.nprobe = int(nprobe)
        self.hnsw_m = int(hnsw_m)
        self.ef_search = int(ef_search)
        self.next_keyframe_id = 0
        self._ids = _Column((), np.int64)
        self._stamps = _Column((), np.float64)
        self._poses: _Column | None = None
        self._signatures: _Column | None = None
        self._has_signature = _Column((), np.bool_)
        self._monotonic = True  # stamps never decrease: the time exclusion is a row suffix
        self._ids_sorted = True  # ids strictly increase: lookup by bisection
        self._id_rows: dict[int, int] | None = None
        self._trained_at = 0  # N when the IVF was (re)trained; 0 = still exact flat
        self._index = self._new_flat() if index != "hnsw" else self._new_hnsw()
        #: Exact queries on a flat index go through int8 first stages (``_Int8Scan``): codes of
        #: the projections onto a few principal axes (fitted once there are enough entries),
        #: then codes of the whole vectors.
        self._int8 = _Int8Scan(self.dim) if index == "flat" else None
        self._int8_axes: _Int8Scan | None = None
        #: ... and before them the ball stage (``_BallPartition``), fitted with the axes.
        self._ball: _BallPartition | None = None
        self._axes_fitted_at = 0
        self._file_stat: tuple[str, int, int, int] | None = None  # last file written or read
        #: Up to this many allowed rows an approximate index is searched exactly (cheap, and a
        #: filtered graph or list search could miss the few rows left early in a drive).
        self.exact_below = 4096

    # ----------------------------------------------------------------------------- indexes
    def _new_flat(self) -> faiss.Index:
        return _faiss().IndexFlatL2(self.dim)

    def _new_hnsw(self) -> faiss.Index:
        return _faiss().IndexHNSWFlat(self.dim, self.hnsw_m)

    @property
    def trained(self) -> bool:
        """True when the IVF has been trained (an ``ivf`` database searches exactly until then)."""
        return self._trained_at > 0

    @property
    def current_nlist(self) -> int:
        """Lists of the trained IVF (0 while untrained or not IVF)."""
        return int(self._ivf().nlist) if self.trained else 0

    def _ivf(self) -> Any:
        return _faiss().extract_index_ivf(self._index)

    def _target_nlist(self, n: int) -> int:
        return self.nlist if self.nlist is not None else max(1, int(round(4 * math.sqrt(n))))

    def _maybe_train(self) -> None:
        """Train (or, with automatic nlist, retrain at 4x growth) the IVF when it has enough data."""
        if self.index_type != "ivf":
            return
        n = len(self)
        if self.trained and (self.nlist is not None or n < 4 * self._trained_at):
            return
        nlist = self._target_nlist(n)
        if n < 40 * nlist:
            return
        self.train_ivf(nlist)

    def train_ivf(self, nlist: int | None = None, seed: int = 1234) -> None:
        """Build the IVF now from all entries (k-means on a sample of 40 per list: FAISS asks for
        at least 39, and training time grows with the sample)."""
        if self.index_type != "ivf":
            raise ValueError(f"train_ivf needs index='ivf', this database is {self.index_type!r}")
        faiss = _faiss()
        n = len(self)
        nlist = int(nlist or self._target_nlist(n))
        if n < nlist:
            raise ValueError(f"cannot train {nlist} IVF lists on {n} entries")
        x = self.descriptors()
        rng = np.random.default_rng(seed)
        sample = x if n <= 40 * nlist else x[np.sort(rng.choice(n, 40 * nlist, replace=False))]
        quantizer = faiss.IndexFlatL2(self.dim)
        ivf = faiss.IndexIVFFlat(quantizer, self.dim, nlist, faiss.METRIC_L2)
        ivf.cp.seed = seed
        ivf.train(np.ascontiguousarray(sample))
        for start in range(0, n, 65536):
            ivf.add(x[start : start + 65536])
        ivf.make_direct_map()
        ivf.own_fields = True
        quantizer.this.disown()
        self._index = ivf
        self._trained_at = n

    # ----------------------------------------------------------------------------- adding
    def __len__(self) -> int:
        return self._ids.n

    @property
    def keyframe_ids(self) -> np.ndarray:
        """Keyframe ids in row order (a copy)."""
        return self._ids.data.copy()

    @property
    def stamps(self) -> np.ndarray:
        """Stamps (s) in row order (a copy)."""
        return self._stamps.data.copy()

    @property
    def signature_len(self) -> int | None:
        """Length of the yaw signatures, None until one was added."""
        return None if self._signatures is None else self._signatures.row_shape[0]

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
        x = np.ascontiguousarray(descriptors, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"descriptors must have shape (n, {self.dim}), got {x.shape}")
        n = len(x)
        st = np.asarray(stamps_s, dtype=np.float64).reshape(-1)
        if st.shape != (n,):
            raise ValueError(f"need one stamp per descriptor: {n} descriptors, {st.size} stamps")
        if not np.isfinite(x).all():
            raise ValueError("descriptors contain NaN or inf")
        if not np.isfinite(st).all():
            raise ValueError("stamps must be finite seconds")
        ids = self._new_ids(n, keyframe_ids)
        pose_rows = self._pose_rows(n, poses)
        sig_rows = self._signature_rows(n, signatures)
        # All checks passed: commit.
        if n == 0:
            return ids
        if (len(self) and st[0] < self._stamps.data[-1]) or (n > 1 and np.any(np.diff(st) < 0)):
            self._monotonic = False
        old_n = len(self)
        with _threads(n):
            self._add_vectors(x)
        self._ids.extend(ids)
        self._stamps.extend(st)
        if pose_rows is not None:
            if self._poses is None:
                self._poses = _Column((12,), np.float64, fill=np.nan)
                self._poses.pad_to(old_n)
            self._poses.extend(pose_rows)
        elif self._poses is not None:
            self._poses.pad_to(old_n + n)
        if sig_rows is not None:
            if self._signatures is None:
                self._signatures = _Column((sig_rows.shape[1],), np.uint8)
                self._signatures.pad_to(old_n)
            self._signatures.extend(sig_rows)
            self._has_signature.extend(np.ones(n, bool) if signatures is not None else np.zeros(n, bool))
        else:
            if self._signatures is not None:
                self._signatures.pad_to(old_n + n)
            self._has_signature.extend(np.zeros(n, bool))
        self.next_keyframe_id = max(self.next_keyframe_id, int(ids.max()) + 1)
        self._maybe_train()
        return ids

    def _add_vectors(self, x: np.ndarray) -> None:
        self._index.add(x)
        if self._int8 is None:
            return
        n = self._index.ntotal
        everything = self._xb(self._index, n)
        self._int8.add(x, everything)
        axes = min(PRINCIPAL_AXES, self.dim // 4)
        refit = n >= PRINCIPAL_FIT_AT and n >= 4 * self._axes_fitted_at
        if refit and (n <= BALL_REFIT_UP_TO or self._ball is None):
            self._ball = _BallPartition(everything)
        elif self._ball is not None:
            self._ball.add(x)
        if axes >= 8 and refit:
            self._int8_axes = _Int8Scan.principal(everything, axes)  # refitted at every 4x growth
        elif self._int8_axes is not None:
            self._int8_axes.add(x, everything)
        if refit:
            self._axes_fitted_at = n

    def _new_ids(self, n: int, keyframe_ids: Any) -> np.ndarray:
        if keyframe_ids is None:
            return np.arange(self.next_keyframe_id, self.next_keyframe_id + n, dtype=np.int64)
        ids = np.asarray([int(i) for i in keyframe_ids], dtype=np.int64)
        if ids.shape != (n,):
            raise ValueError(f"need one keyframe id per descriptor: {n} descriptors, {ids.size} ids")
        if len(np.unique(ids)) != n:
            raise ValueError("keyframe ids in one batch must be unique")
        existing = self._ids.data
        if len(existing) and (not self._ids_sorted or ids.min() <= existing[-1]):
            clash = np.intersect1d(ids, existing)
            if clash.size:
                raise ValueError(f"keyframe id {int(clash[0])} is already in the database")
        if (len(existing) and ids[0] <= existing[-1]) or np.any(np.diff(ids) <= 0):
            self._ids_sorted = False
        self._id_rows = None
        return ids

    def _pose_rows(self, n: int, poses: np.ndarray | None) -> np.ndarray | None:
        if poses is None:
            return None
        p = np.asarray(poses, dtype=np.float64)
        if p.shape != (n, 4, 4):
            raise ValueError(f"pose must be a 4x4 matrix (batch: (n, 4, 4)), got shape {p.shape[1:]}")
        if not np.isfinite(p).all():
            raise ValueError("pose contains NaN or inf")
        return p[:, :3, :].reshape(n, 12)

    def _signature_rows(self, n: int, signatures: np.ndarray | None) -> np.ndarray | None:
        if signatures is None:
            return None if self._signatures is None else np.zeros((n, self._signatures.row_shape[0]), np.uint8)
        s = np.asarray(signatures)
        if s.ndim != 2 or s.shape[0] != n or s.shape[1] == 0:
            raise ValueError(f"signature must be a non-empty 1-D uint8 array, got shape {s.shape[1:]}")
        if s.dtype != np.uint8:
            if not np.issubdtype(s.dtype, np.integer) or s.min() < 0 or s.max() > 255:
                raise ValueError(f"signature must be uint8 (0..255), got dtype {s.dtype}")
            s = s.astype(np.uint8)
        if self._signatures is not None and s.shape[1] != self._signatures.row_shape[0]:
            raise ValueError(f"signature length {s.shape[1]} differs from this database's {self._signatures.row_shape[0]}")
        return s

    # ----------------------------------------------------------------------------- accessors
    def row(self, keyframe_id: int) -> int:
        """Row of a keyframe id; KeyError when absent."""
        ids = self._ids.data
        if self._ids_sorted:
            r = int(np.searchsorted(ids, keyframe_id))
            if r < len(ids) and ids[r] == keyframe_id:
                return r
            raise KeyError(f"keyframe id {keyframe_id} is not in the database")
        if self._id_rows is None:
            self._id_rows = {int(k): i for i, k in enumerate(ids)}
        try:
            return self._id_rows[int(keyframe_id)]
        except KeyError:
            raise KeyError(f"keyframe id {keyframe_id} is not in the database") from None

    def descriptor(self, keyframe_id: int) -> np.ndarray:
        """Descriptor of a keyframe id (float32, a copy)."""
        return self.descriptor_at(self.row(keyframe_id))

    def descriptor_at(self, row: int) -> np.ndarray:
        """Descriptor of a row (float32, a copy)."""
        if not 0 <= row < len(self):
            raise IndexError(f"row {row} out of range for {len(self)} entries")
        return self._index.reconstruct(int(row))

    def descriptors(self) -> np.ndarray:
        """All descriptors in row order, (N, dim) float32 (a copy)."""
        n = len(self)
        if n == 0:
            return np.zeros((0, self.dim), np.float32)
        flat = self._flat_storage()
        if flat is not None:
            return self._xb(flat, n).copy()
        return self._index.reconstruct_n(0, n)

    def signature(self, keyframe_id: int) -> np.ndarray | None:
        """Yaw signature of a keyframe id (uint8 copy), None when it has none."""
        return self._signature_at(self.row(keyframe_id))

    def pose(self, keyframe_id: int) -> np.ndarray | None:
        """Pose (4x4 float64) of a keyframe id, None when it has none."""
        return self._pose_at(self.row(keyframe_id))

    def stamp(self, keyframe_id: int) -> float:
        """Stamp (s) of a keyframe id."""
        return float(self._stamps.data[self.row(keyframe_id)])

    def _signature_at(self, r: int) -> np.ndarray | None:
        if self._signatures is None or not self._has_signature.data[r]:
            return None
        return self._signatures.data[r].copy()

    def _pose_at(self, r: int) -> np.ndarray | None:
        if self._poses is None:
            return None
        p = self._poses.data[r]
        if np.isnan(p[0]):
            return None
        out = np.eye(4)
        out[:3, :] = p.reshape(3, 4)
        return out

    def _flat_storage(self) -> Any:
        """The IndexFlatL2 holding the vectors (flat, untrained IVF, HNSW storage), else None."""
        faiss = _faiss()
        if self.index_type == "hnsw":
            return faiss.downcast_index(self._index.storage)
        if self.trained:
            return None
        return self._index

    @staticmethod
    def _xb(flat: Any, n: int) -> np.ndarray:
        return _faiss().rev_swig_ptr(flat.get_xb(), n * flat.d).reshape(n, flat.d)

    # ----------------------------------------------------------------------------- query
    def allowed_rows(self, stamp_s: float) -> int | np.ndarray:
        """Rows a query at ``stamp_s`` may return: a row count (a prefix) while stamps never
        decreased, else a boolean mask."""
        n = len(self)
        frames_limit = max(0, n - self.exclude_recent_frames)
        cutoff = float(stamp_s) - self.exclude_recent_s
        stamps = self._stamps.data
        if self._monotonic:
            return min(frames_limit, int(np.searchsorted(stamps, cutoff, side="right")))
        mask = stamps <= cutoff
        mask[frames_limit:] = False
        return mask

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
        q = np.asarray(descriptor, dtype=np.float32).reshape(-1)
        if q.shape != (self.dim,):
            raise ValueError(f"descriptor must have shape ({self.dim},), got {np.shape(descriptor)}")
        if not np.isfinite(q).all():
            raise ValueError("query descriptor contains NaN or inf")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if not math.isfinite(stamp_s):
            raise ValueError(f"stamp_s must be finite, got {stamp_s}")
        allowed: int | np.ndarray = len(self) if not exclude else self.allowed_rows(stamp_s)
        count = int(allowed) if isinstance(allowed, int) else int(allowed.sum())
        fetch = min(max(k, candidates or 0), count)
        if fetch == 0:
            return []
        with _threads(1):
            dist2, rows = self._search(q, fetch, allowed, count)
        out: list[Match] = []
        for d2, r in zip(dist2, rows):
            dist = math.sqrt(max(float(d2), 0.0))
            if max_distance is not None and dist > max_distance:
                break
            out.append(self._match(int(r), dist))
            if len(out) == k:
                break
        return out

    def _match(self, r: int, dist: float) -> Match:
        return Match(
            keyframe_id=int(self._ids.data[r]),
            stamp_s=float(self._stamps.data[r]),
            distance=dist,
            pose=self._pose_at(r),
            signature=self._signature_at(r),
            index=r,
        )

    def _selector(self, allowed: int | np.ndarray) -> tuple[Any, list[Any]]:
        faiss = _faiss()
        if isinstance(allowed, int):
            sel = faiss.IDSelectorRange(0, allowed, self.trained)  # IVF lists hold sorted ids
            return sel, [sel]
        bits = np.packbits(allowed, bitorder="little")
        sel = faiss.IDSelectorBitmap(len(bits), faiss.swig_ptr(bits))
        return sel, [sel, bits]

    def _search(self, q: np.ndarray, fetch: int, allowed: int | np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Squared distances and rows of the ``fetch`` nearest allowed entries.

        Approximate indexes fall back to an exact search when few rows are allowed (early in a
        drive) or when the filtered graph or probed lists returned fewer than ``fetch``."""
        flat = self._flat_storage()
        if flat is not None and (self.index_type != "hnsw" or count <= self.exact_below):
            return self._exact(flat, q, fetch, allowed)
        if self.index_type == "ivf":
            nlist = self.current_nlist
            if count > self.exact_below:
                d2, rows = self._ivf_search(q, fetch, allowed, min(self.nprobe, nlist))
                if len(rows) == fetch:
                    return d2, rows
            return self._ivf_search(q, fetch, allowed, nlist)
        faiss = _faiss()
        sel, keep = self._selector(allowed)
        params = faiss.SearchParametersHNSW(sel=sel, efSearch=max(self.ef_search, fetch))
        d2, rows = self._index.search(q[None], fetch, params=params)
        del keep
        ok = rows[0] >= 0
        if ok.sum() < fetch:
            return self._exact(flat, q, fetch, allowed)
        return d2[0][ok], rows[0][ok]

    def _ivf_search(self, q: np.ndarray, fetch: int, allowed: int | np.ndarray, nprobe: int) -> tuple[np.ndarray, np.ndarray]:
        sel, keep = self._selector(allowed)
        params = _faiss().SearchParametersIVF(sel=sel, nprobe=nprobe)
        d2, rows = self._index.search(q[None], fetch, params=params)
        del keep
        ok = rows[0] >= 0
        return d2[0][ok], rows[0][ok]

    def _exact(self, flat: Any, q: np.ndarray, fetch: int, allowed: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact search over the allowed rows of an IndexFlatL2 (FAISS with an ID selector),
        through the int8 first stages where the database has them."""
        faiss = _faiss()
        staged = self._int8 is not None and flat is self._index
        xb = self._xb(flat, len(self)) if staged else None
        if staged and self._ball is not None and self._ball.worth_trying():
            found = self._ball.search(q, xb, fetch, allowed)
            if found is not None:
                return found
        sel, keep = self._selector(allowed)  # FAISS's row filter, for the code stages and the scan
        if staged:
            for stage in (self._int8_axes, self._int8):
                found = stage.search(q, xb, fetch, sel) if stage is not None and stage.worth_trying() else None
                if found is not None:
                    return found
        d2, rows = flat.search(q[None], fetch, params=faiss.SearchParameters(sel=sel))
        del keep
        ok = rows[0] >= 0
        return d2[0][ok], rows[0][ok]

    # ----------------------------------------------------------------------------- sizes
    def with_index(self, index: str) -> DescriptorDatabase:
        """A copy of this database's entries in an index of another type."""
        out = DescriptorDatabase(
            self.dim, index=index, exclude_recent_s=self.exclude_recent_s, exclude_recent_frames=self.exclude_recent_frames,
            model_sha256=self.model_sha256, descriptor=self.descriptor_name, sensor=self.sensor,
            nlist=self.nlist, nprobe=self.nprobe, hnsw_m=self.hnsw_m, ef_search=self.ef_search,
        )
        n = len(self)
        if n:
            poses = None
            if self._poses is not None:
                rows = self._poses.data.reshape(n, 3, 4)
                poses = np.concatenate([rows, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (n, 1, 1))], axis=1)
                if not np.isfinite(poses).all():  # some entries without a pose: keep them apart
                    poses = None
            out.add_batch(self.descriptors(), self._stamps.data.copy(), self._ids.data.copy(), poses,
                          self._signatures.data.copy() if self._signatures is not None else None)
            if self._poses is not None and poses is None:
                out._poses = _Column((12,), np.float64, fill=np.nan)
                out._poses.extend(self._poses.data.copy())
            out._has_signature = _Column((), np.bool_)
            out._has_signature.extend(self._has_signature.data.copy())
        out.next_keyframe_id = self.next_keyframe_id
        return out

    def bytes_per_entry(self) -> dict[str, float]:
        """Memory per entry by part (descriptor storage, index overhead, metadata) and in all."""
        n = max(len(self), 1)
        parts = {"descriptor": 4.0 * self.dim, "index": 0.0, "metadata": 8.0 + 8.0 + 1.0}
        if self._int8 is not None:
            parts["index"] = float(self.dim)  # the int8 codes
            if self._int8_axes is not None:
                parts["index"] += self._int8_axes.dim
            if self._ball is not None:
                parts["index"] += 4.0  # its member row number
        if self.index_type == "hnsw":
            h = self._index.hnsw
            parts["index"] = (h.neighbors.size() * 4 + h.levels.size() * 4 + h.offsets.size() * 8) / n
        elif self.trained:
            ivf = self._ivf()
            parts["index"] = 8.0 + 8.0 + ivf.nlist * self.dim * 4 / n  # list ids, direct map, centroids
        if self._poses is not None:
            parts["metadata"] += 12 * 8
        if self._signatures is not None:
            parts["metadata"] += self._signatures.row_shape[0]
        parts["total"] = sum(parts.values())
        return parts

    # ----------------------------------------------------------------------------- files
    def _header_fields(self) -> dict[str, Any]:
        return {
            "format": "mptf_ros.DescriptorDatabase",
            "format_version": FORMAT_VERSION,
            "model_sha256": self.model_sha256,
            "descriptor": self.descriptor_name,
            "sensor": self.sensor,
            "dim": self.dim,
            "index": self.index_type,
            "count": len(self),
            "next_keyframe_id": self.next_keyframe_id,
            "exclude_recent_s": self.exclude_recent_s,
            "exclude_recent_frames": self.exclude_recent_frames,
            "nlist": self.nlist,
            "nprobe": self.nprobe,
            "hnsw_m": self.hnsw_m,
            "ef_search": self.ef_search,
            "trained_at": self._trained_at,
            "signature_len": self.signature_len,
            "faiss_version": _faiss().__version__,
            "saved_unix_s": time.time(),
        }

    def _arrays(self) -> dict[str, np.ndarray]:
        arrays: dict[str, np.ndarray] = {"keyframe_ids": self._ids.data, "stamps": self._stamps.data}
        if self._poses is not None:
            arrays["poses"] = self._poses.data
        if self._signatures is not None:
            arrays["signatures"] = self._signatures.data
            arrays["has_signature"] = self._has_signature.data
        if self.index_type == "flat" or (self.index_type == "ivf" and not self.trained):
            arrays["descriptors"] = self.descriptors() if len(self) else np.zeros((0, self.dim), np.float32)
        else:  # the index holds the vectors; its own serialisation keeps the graph or the lists
            arrays["faiss_index"] = _faiss().serialize_index(self._index)
        return arrays

    def save(self, path: str | os.PathLike[str], overwrite: bool = False) -> None:
        """Write the database atomically to ``path`` (temp file in the same folder, fsync, rename).

        An existing file is replaced only when it is a valid database of the same model,
        descriptor and dim (or the file this object last saved or loaded), unless ``overwrite``.
        """
        path = _resolve_target(Path(path))
        if path.exists():
            _require_regular(path, path.stat())
        if path.exists() and not overwrite and not self._is_own_file(path):
            try:
                DescriptorDatabase._check_file(
                    path, self.model_sha256, self.descriptor_name, self.dim, verify_payload=True
                )
            except DatabaseError as err:
                raise DatabaseError(f"refusing to overwrite {path}: {err}") from err
        folder = path.parent if str(path.parent) else Path(".")
        folder.mkdir(parents=True, exist_ok=True)
        _remove_stale_temps(path)
        arrays = self._arrays()
        specs, offset = [], 0
        payload_hash = hashlib.sha256()
        for name, a in arrays.items():
            a = np.ascontiguousarray(a)
            arrays[name] = a
            specs.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset, "nbytes": a.nbytes})
            offset += a.nbytes
            payload_hash.update(memoryview(a).cast("B") if a.nbytes else b"")
        header = self._header_fields()
        header.update({"arrays": specs, "payload_nbytes": offset, "payload_sha256": payload_hash.hexdigest()})
        head = json.dumps(header, sort_keys=True).encode()
        tmp = folder / f".{path.name}.tmp-{os.getpid()}-{os.urandom(4).hex()}"
        try:
            with open(tmp, "xb") as f:
                f.write(_PREFIX.pack(_MAGIC, len(head), hashlib.sha256(head).digest()))
                f.write(head)
                for a in arrays.values():
                    if a.nbytes:
                        f.write(memoryview(a).cast("B"))
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        _fsync_dir(folder)
        self._remember_file(path)

    def _remember_file(self, path: Path) -> None:
        st = path.stat()
        self._file_stat = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)

    def _is_own_file(self, path: Path) -> bool:
        if self._file_stat is None:
            return False
        st = path.stat()
        return self._file_stat == (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)

    @staticmethod
    def _check_file(
        path: Path,
        expected_model_sha256: str | None,
        expected_descriptor: str | None,
        expected_dim: int | None,
        verify_payload: bool,
    ) -> tuple[dict[str, Any], bytes]:
        """Read and check a file; returns its header and (when verified) its payload bytes."""
        header, offset, size = _read_header(path)
        _check_match(path, header, expected_model_sha256, expected_descriptor, expected_dim)
        if not verify_payload:
            return header, b""
        with open(path, "rb") as f:
            f.seek(offset)
            payload = f.read(size)
        if len(payload) != size or hashlib.sha256(payload).hexdigest() != header["payload_sha256"]:
            raise DatabaseError(f"{path} is corrupt: payload checksum mismatch")
        return header, payload

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        expected_model_sha256: str | None = None,
        expected_descriptor: str | None = None,
        expected_dim: int | None = None,
        exclude_recent_s: float | None = None,
        exclude_recent_frames: int | None = None,
    ) -> DescriptorDatabase:
        """Read a database written by ``save``; never modifies the file.

        Raises DatabaseError for a missing, truncated or corrupt file, an unknown format
        version, or a file made by another model (sha256), descriptor or dim. The exclusion
        windows saved in the file can be overridden.
        """
        path = Path(path)
        header, payload = cls._check_file(path, expected_model_sha256, expected_descriptor, expected_dim, True)
        try:
            db = cls._from_parts(header, payload)
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise DatabaseError(f"{path} is not a usable database: {err}") from err
        if exclude_recent_s is not None:
            db.exclude_recent_s = float(exclude_recent_s)
        if exclude_recent_frames is not None:
            db.exclude_recent_frames = int(exclude_recent_frames)
        db._remember_file(path)
        return db

    @classmethod
    def _from_parts(cls, h: dict[str, Any], payload: bytes) -> DescriptorDatabase:
        db = cls(
            dim=int(h["dim"]),
            index=h["index"],
            exclude_recent_s=float(h["exclude_recent_s"]),
            exclude_recent_frames=int(h["exclude_recent_frames"]),
            model_sha256=h["model_sha256"],
            descriptor=h["descriptor"],
            sensor=h["sensor"],
            nlist=h["nlist"],
            nprobe=int(h["nprobe"]),
            hnsw_m=int(h["hnsw_m"]),
            ef_search=int(h["ef_search"]),
        )
        arrays = {}
        for spec in h["arrays"]:
            dtype = np.dtype(spec["dtype"])
            if dtype.hasobject:
                raise ValueError(f"array {spec['name']} has an object dtype")
            a = np.frombuffer(payload, dtype=dtype, count=int(np.prod(spec["shape"])), offset=spec["offset"])
            arrays[spec["name"]] = a.reshape(spec["shape"])
        n = int(h["count"])
        ids, stamps = arrays["keyframe_ids"], arrays["stamps"]
        if ids.shape != (n,) or stamps.shape != (n,):
            raise ValueError(f"keyframe_ids/stamps shapes {ids.shape}/{stamps.shape} do not match count {n}")
        if "faiss_index" in arrays:
            index = _faiss().deserialize_index(np.ascontiguousarray(arrays["faiss_index"]))
            if index.d != db.dim or index.ntotal != n:
                raise ValueError(f"FAISS index has dim {index.d} and {index.ntotal} vectors, expected {db.dim} and {n}")
            db._index = index
            db._trained_at = int(h["trained_at"]) if h["index"] == "ivf" else 0
            if db._trained_at and not isinstance(_faiss().downcast_index(index), _faiss().IndexIVFFlat):
                raise ValueError("a trained IVF database must hold an IndexIVFFlat")
        else:
            x = arrays["descriptors"]
            if x.shape != (n, db.dim):
                raise ValueError(f"descriptors shape {x.shape} does not match ({n}, {db.dim})")
            if n:
                db._add_vectors(np.ascontiguousarray(x))
        db._ids.extend(ids)
        db._stamps.extend(stamps)
        if "poses" in arrays:
            db._poses = _Column((12,), np.float64, fill=np.nan)
            db._poses.extend(arrays["poses"].reshape(n, 12))
        if "signatures" in arrays:
            sig = arrays["signatures"]
            db._signatures = _Column((int(h["signature_len"]),), np.uint8)
            db._signatures.extend(sig.reshape(n, -1))
            db._has_signature.extend(arrays["has_signature"].reshape(n))
        else:
            db._has_signature.extend(np.zeros(n, bool))
        db.next_keyframe_id = int(h["next_keyframe_id"])
        db._monotonic = bool(n < 2 or np.all(np.diff(stamps) >= 0))
        db._ids_sorted = bool(n < 2 or np.all(np.diff(ids) > 0))
        if n and db.next_keyframe_id <= int(ids.max()):
            raise ValueError("next_keyframe_id is not above the stored ids")
        return db


def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON header of a database file (checked against its own checksum), without loading it."""
    return _read_header(Path(path))[0]


def _read_header(path: Path) -> tuple[dict[str, Any], int, int]:
    """Header dict, payload offset and payload size; DatabaseError on any inconsistency."""
    try:
        st = path.stat()
        _require_regular(path, st)
        size = st.st_size
        with open(path, "rb") as f:
            prefix = f.read(_PREFIX.size)
            if not _MAGIC.startswith(prefix[: len(_MAGIC)]):
                raise DatabaseError(f"{path} is not an mptf_ros descriptor database (bad magic bytes)")
            if len(prefix) < _PREFIX.size:
                raise DatabaseError(f"{path} is truncated ({size} bytes): not a complete database file")
            magic, head_len, head_sha = _PREFIX.unpack(prefix)
            if magic != _MAGIC:
                raise DatabaseError(f"{path} is not an mptf_ros descriptor database (bad magic bytes)")
            if head_len > _MAX_HEADER or _PREFIX.size + head_len > size:
                raise DatabaseError(f"{path} is truncated or corrupt: header length {head_len}, file size {size}")
            head = f.read(head_len)
    except FileNotFoundError as err:
        raise DatabaseError(f"database file {path} does not exist") from err
    except IsADirectoryError as err:
        raise DatabaseError(f"database path {path} is a directory") from err
    except OSError as err:
        raise DatabaseError(f"cannot read database file {path}: {err}") from err
    if hashlib.sha256(head).digest() != head_sha:
        raise DatabaseError(f"{path} is corrupt: header checksum mismatch")
    try:
        header = json.loads(head)
    except ValueError as err:
        raise DatabaseError(f"{path} is corrupt: header is not JSON") from err
    if not isinstance(header, dict) or header.get("format") != "mptf_ros.DescriptorDatabase":
        raise DatabaseError(f"{path} is not an mptf_ros descriptor database")
    version = header.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
        raise DatabaseError(f"{path} has format version {version!r}; this mptf_ros reads versions 1..{FORMAT_VERSION}")
    offset = _PREFIX.size + head_len
    payload_size = header.get("payload_nbytes")
    if not isinstance(payload_size, int) or offset + payload_size != size:
        raise DatabaseError(
            f"{path} is truncated or corrupt: expected {offset + (payload_size or 0)} bytes, found {size}"
        )
    return header, offset, payload_size


def _check_match(
    path: Path,
    header: dict[str, Any],
    model_sha256: str | None,
    descriptor: str | None,
    dim: int | None,
) -> None:
    if model_sha256 is not None and header.get("model_sha256") != model_sha256:
        raise DatabaseError(
            f"{path} was made by another model (sha256 {str(header.get('model_sha256'))[:12] or 'none'}..., "
            f"this model {model_sha256[:12] or 'none'}...): its descriptors are not comparable"
        )
    if descriptor is not None and header.get("descriptor") != descriptor:
        raise DatabaseError(f"{path} holds {header.get('descriptor')!r} descriptors, expected {descriptor!r}")
    if dim is not None and header.get("dim") != dim:
        raise DatabaseError(f"{path} holds {header.get('dim')}-d descriptors, expected {dim}-d")


def _resolve_target(path: Path) -> Path:
    """``path`` with symbolic links followed: a save through a link replaces its target (the
    link stays a link), and a dangling link names the file to create."""
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def _require_regular(path: Path, st: os.stat_result) -> None:
    """Refuse a database path that is not a regular file (a FIFO would hang a read)."""
    if stat.S_ISREG(st.st_mode):
        return
    kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
            else "a socket" if stat.S_ISSOCK(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
            else "not a regular file")
    raise DatabaseError(f"database path {path} is {kind}, not a regular file")


def open_database(cfg: Any, backend: Any, log: Any = None) -> DescriptorDatabase:
    """The database a ``RecognizerConfig`` asks for: loaded from ``database_path`` when that
    file exists (checked against the back end's model, descriptor and dim), else a new one.

    The config applies to a loaded map: its exclusion windows replace the file's, and a map
    saved with another ``index`` is rebuilt into the configured one (its next save writes
    that). ``log(line)`` hears about each such change.
    """
    say = log or (lambda line: None)
    path = Path(cfg.database_path) if cfg.database_path else None
    if path is None or not (path.exists() or path.is_symlink()):
        return DescriptorDatabase(
            backend.dim, index=cfg.index, exclude_recent_s=cfg.exclude_recent_s,
            exclude_recent_frames=cfg.exclude_recent_frames, model_sha256=backend.model_sha256,
            descriptor=backend.name, sensor=backend.sensor.name,
        )
    db = DescriptorDatabase.load(path, expected_model_sha256=backend.model_sha256,
                                 expected_descriptor=backend.name, expected_dim=backend.dim)
    for name in ("exclude_recent_s", "exclude_recent_frames"):
        saved, wanted = getattr(db, name), getattr(cfg, name)
        if saved != wanted:
            say(f"{path}: {name} {wanted} from the config replaces the map's {saved}")
            setattr(db, name, type(saved)(wanted))
    if db.index_type != cfg.index:
        say(f"{path}: rebuilding the map's {db.index_type} index as {cfg.index} (the config's index)")
        db = db.with_index(cfg.index)
    return db


def _remove_stale_temps(path: Path) -> None:
    """Delete temp files of earlier saves to ``path`` whose process no longer runs."""
    pattern = re.compile(_TMP_RE.format(name=re.escape(path.name)))
    folder = path.parent if str(path.parent) else Path(".")
    for entry in folder.iterdir():
        m = pattern.match(entry.name)
        if not m:
            continue
        pid = int(m.group(1))
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            entry.unlink(missing_ok=True)
        except PermissionError:
            pass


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
