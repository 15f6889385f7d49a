"""Exact nearest-neighbour search over a flat index, in stages that prove their answer.

An exact query could simply scan every allowed float32 vector (FAISS ``IndexFlatL2`` with an ID
selector). ``ExactSearch`` first tries a list of stages, each of which either returns the
answer that scan would give, with a proof (a lower bound on the distance of every row it did
not re-rank exactly), or declines; the first answer wins, and when all decline the plain scan
runs. Results are therefore always those of the plain scan, which ``exact_stages=False`` runs
alone. The stages, cheapest first:

* ``BallPartition``: k-means clusters with radii; the triangle inequality rules out whole
  clusters (places visited again and again).
* ``Int8Scan.principal``: int8 codes of the projections onto a few principal axes.
* ``Int8Scan``: int8 codes of the whole vectors.

A stage that answers under a quarter of the recent queries is skipped (and re-tried every
16th query). The stages live in memory only and are rebuilt when a database is loaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from mptf_ros.database.indexes import faiss_module, selector, vectors_of
from mptf_ros.database.store import Column

__all__ = ["ExactQuery", "ExactSearch", "SearchStage", "BallPartition", "Int8Scan", "squared_distances"]


@dataclass
class ExactQuery:
    """One exact query: the query vector, the IndexFlatL2 searched, how many nearest rows to
    return and which rows are allowed (a row count: a prefix; or a boolean row mask)."""

    q: np.ndarray
    flat: Any
    fetch: int
    allowed: int | np.ndarray

    @cached_property
    def xb(self) -> np.ndarray:
        """The index's vectors, a view (only the stages read them)."""
        return vectors_of(self.flat, int(self.flat.ntotal))

    @cached_property
    def _selector(self) -> tuple[Any, list[Any]]:
        return selector(self.allowed)

    @property
    def selector(self) -> Any:
        """The allowed rows as a FAISS ID selector, built on first use (a stage that answers
        from its own row lists never needs it)."""
        return self._selector[0]

class SearchStage:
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

    def search(self, query: ExactQuery) -> tuple[np.ndarray, np.ndarray] | None:
        """The query's answer as a plain exact scan gives it (squared float32 distances and
        rows, nearest first), or None: the stage cannot prove it and declines."""
        raise NotImplementedError


#: The ball stage: about this many rows per cluster, at most BALL_MAX_LISTS clusters, fitted
#: with the principal axes (PRINCIPAL_FIT_AT entries, again at every 4x growth) up to
#: BALL_REFIT_UP_TO entries (a refit assigns every row); later rows join the nearest cluster.
BALL_ROWS_PER_LIST = 40  # FAISS's k-means wants at least 39 points per centroid
BALL_MAX_LISTS = 256
BALL_REFIT_UP_TO = 1 << 18
BALL_FIRST = 2  # nearest clusters whose rows give the first bound


class BallPartition(SearchStage):
    """k-means clusters of a flat index's rows, each with a radius that bounds its rows.

    By the triangle inequality no row of cluster i is nearer to q than ``|q - c_i| - r_i``.
    The two nearest clusters' rows give tau >= the true ``fetch``-th distance; the clusters whose
    bound is within tau hold every answer and are re-ranked exactly. Where places are visited
    again and again (clusters much tighter than their gaps) a query reads a few percent of
    the rows; where the bound keeps more than a quarter of them the stage declines.
    """

    def __init__(self, x: np.ndarray, seed: int = 0) -> None:
        super().__init__()
        faiss = faiss_module()
        n, d = x.shape
        lists = int(np.clip(n // BALL_ROWS_PER_LIST, 1, BALL_MAX_LISTS))
        kmeans = faiss.Kmeans(d, lists, niter=10, seed=seed, max_points_per_centroid=64, verbose=False)
        kmeans.train(np.ascontiguousarray(x, dtype=np.float32))
        self.centroids = np.ascontiguousarray(kmeans.centroids, dtype=np.float32)
        self.radius = np.zeros(lists, np.float32)
        self.members = [Column((), np.int32) for _ in range(lists)]
        self.rows_of = [c.data for c in self.members]  # views, renewed when a cluster grows
        self.sizes = np.zeros(lists, np.int64)
        self.rows = 0
        self.add(x)

    def add(self, x: np.ndarray) -> None:
        """Put the next ``len(x)`` rows into their nearest clusters, widening the radii."""
        if not len(x):
            return
        _, nearest = faiss_module().knn(x, self.centroids, 1)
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

    def search(self, query: ExactQuery) -> tuple[np.ndarray, np.ndarray] | None:
        """The ``fetch`` nearest allowed rows as an exact search gives them (squared float32
        distances, rows), or None when the clusters cannot narrow the search enough."""
        faiss = faiss_module()
        xb, fetch, allowed = query.xb, query.fetch, query.allowed
        q = np.ascontiguousarray(query.q, dtype=np.float32)  # swig_ptr reads raw memory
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
        tau = math.sqrt(float(np.partition(squared_distances(q, xb, near), fetch - 1)[fetch - 1])) * (1 + 1e-5) + 1e-7
        keep = np.flatnonzero(low <= tau)
        answered = int(self.sizes[keep].sum()) <= self.rows // 4
        self._record(answered)
        if not answered:
            return None
        rows = allowed_of(np.concatenate([self.rows_of[c] for c in keep]))
        d2 = squared_distances(q, xb, rows)
        if fetch == 1:
            best = np.flatnonzero(d2 == d2.min())
        else:
            best = np.argpartition(d2, fetch - 1)[:fetch] if fetch < len(rows) else np.arange(len(rows))
        if len(best) > 1:
            best = best[np.lexsort((rows[best], d2[best]))[:fetch]]  # nearest first, ties by row as a scan
        return d2[best], rows[best].astype(np.int64)


def squared_distances(q: np.ndarray, xb: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Squared float32 L2 distances from ``q`` to the rows ``rows`` of ``xb`` (FAISS, no copy)."""
    faiss = faiss_module()
    q = np.ascontiguousarray(q, dtype=np.float32)
    ids = np.ascontiguousarray(rows, dtype=np.int64)
    out = np.empty(len(ids), np.float32)
    ptr = faiss.swig_ptr
    faiss.fvec_L2sqr_by_idx(ptr(out), ptr(q), ptr(xb), ptr(ids), q.shape[0], 1, len(ids))
    return out


#: The projected int8 stage: this many principal axes (at most a quarter of the dimensions),
#: fitted once a flat database holds this many entries.
PRINCIPAL_AXES = 64
PRINCIPAL_FIT_AT = 2048


class Int8Scan(SearchStage):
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
        self.index = faiss_module().IndexScalarQuantizer(self.dim, faiss_module().ScalarQuantizer.QT_8bit_direct_signed)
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

    def search(self, query: ExactQuery) -> tuple[np.ndarray, np.ndarray] | None:
        """The ``fetch`` nearest allowed rows as an exact search would give them
        (squared float32 distances, rows), or None when the error bound cannot prove it.

        FAISS compares int8 codes with an int8 query, so the query is rounded here (and its
        rounding error e_q kept); with code distance a_j the true distance is then
        t_j >= a_j - e_q - max_error. The exact distances of the ``fetch`` rows nearest by code
        give tau >= the true fetch-th distance, so only rows whose bound is within tau can
        belong to the answer: those are re-ranked exactly, and the answer is proved when even
        the last fetched row is beyond tau.
        """
        faiss = faiss_module()
        q, xb, fetch = query.q, query.xb, query.fetch
        wide = max(self.wide, 4 * fetch)
        qy = self._map(q[None]) * np.float32(self.scale)
        q_code = np.clip(np.rint(qy), -127.0, 127.0)  # integers: FAISS's own rounding is exact
        q_error = float(np.linalg.norm(qy - q_code)) * (1 + 1e-5)
        d2_code, rows = self.index.search(q_code, wide, params=faiss.SearchParameters(sel=query.selector))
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
    def principal(cls, x: np.ndarray, axes: int, sample: int = 4096, seed: int = 0) -> Int8Scan:
        """A projected stage on the ``axes`` principal axes of (a sample of) ``x``, holding ``x``."""
        rng = np.random.default_rng(seed)
        pick = x if len(x) <= sample else x[np.sort(rng.choice(len(x), sample, replace=False))]
        centre = pick.mean(axis=0, dtype=np.float64)
        _, _, vt = np.linalg.svd(pick - centre, full_matrices=False)
        basis, _ = np.linalg.qr(vt[:axes].T)  # orthonormal to working precision
        stage = cls(x.shape[1], basis, centre, wide=cls.WIDE_PROJECTED)
        stage.add(x, x)
        return stage


class ExactSearch:
    """Exact search of a flat index: the stages (when ``staged``), then the plain FAISS scan.

    ``add`` keeps the stages in step with the index: the codes take every row, the clusters
    and the principal axes are fitted at ``PRINCIPAL_FIT_AT`` entries and refitted at every 4x
    growth (the clusters only up to ``BALL_REFIT_UP_TO``; later rows join their nearest one).
    """

    def __init__(self, dim: int, staged: bool) -> None:
        self.dim = dim
        self.staged = staged
        self.int8: Int8Scan | None = Int8Scan(dim) if staged else None
        self.int8_axes: Int8Scan | None = None
        self.ball: BallPartition | None = None
        self._fitted_at = 0

    @property
    def stages(self) -> list[SearchStage]:
        """The stages in the order they are tried (those fitted so far)."""
        return [s for s in (self.ball, self.int8_axes, self.int8) if s is not None]

    def add(self, x: np.ndarray, everything: np.ndarray) -> None:
        """Take the new rows ``x``; ``everything`` is all of the index's rows after the add."""
        if self.int8 is None:
            return
        n = len(everything)
        self.int8.add(x, everything)
        axes = min(PRINCIPAL_AXES, self.dim // 4)
        refit = n >= PRINCIPAL_FIT_AT and n >= 4 * self._fitted_at
        if refit and (n <= BALL_REFIT_UP_TO or self.ball is None):
            self.ball = BallPartition(everything)
        elif self.ball is not None:
            self.ball.add(x)
        if axes >= 8 and refit:
            self.int8_axes = Int8Scan.principal(everything, axes)  # refitted at every 4x growth
        elif self.int8_axes is not None:
            self.int8_axes.add(x, everything)
        if refit:
            self._fitted_at = n

    def search(self, flat: Any, q: np.ndarray, fetch: int, allowed: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Squared distances and rows of the ``fetch`` nearest allowed rows of the IndexFlatL2
        ``flat``, nearest first (ties by row), exactly as a plain scan gives them."""
        query = ExactQuery(q, flat, fetch, allowed)
        for stage in self.stages:
            found = stage.search(query) if stage.worth_trying() else None
            if found is not None:
                return found
        d2, rows = flat.search(q[None], fetch, params=faiss_module().SearchParameters(sel=query.selector))
        ok = rows[0] >= 0
        return d2[0][ok], rows[0][ok]

    def bytes_per_entry(self) -> float:
        """Memory per entry of the stages: the codes, the projected codes, a cluster member row."""
        size = 0.0
        if self.int8 is not None:
            size = float(self.dim)
            if self.int8_axes is not None:
                size += self.int8_axes.dim
            if self.ball is not None:
                size += 4.0
        return size

