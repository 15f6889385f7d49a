"""The FAISS index that holds a database's descriptors: flat, IVF or HNSW.

``flat`` is an ``IndexFlatL2`` (exact; ``exact.py`` searches it in stages). ``ivf`` starts as a
flat index too and becomes an ``IndexIVFFlat`` with an exact quantiser once it holds
``40 * nlist`` entries (``nlist`` None: ``4 * sqrt(N)``, retrained at every 4x growth).
``hnsw`` is an ``IndexHNSWFlat``. The descriptors live only here (no second copy).

Row filters (the exclusion windows) go to FAISS as an ID selector, so no filtering happens in
Python.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import faiss

__all__ = ["INDEX_TYPES", "VectorIndex", "faiss_module", "selector", "threads", "vectors_of"]

#: Index types accepted by ``DescriptorDatabase(index=...)``.
INDEX_TYPES = ("flat", "ivf", "hnsw")


def faiss_module() -> Any:
    """FAISS, imported when first needed (a heavy import the core should not pay up front)."""
    import faiss

    return faiss


@contextmanager
def threads(n_items: int) -> Iterator[None]:
    """One OpenMP thread for small jobs: FAISS's thread start-up costs more than a
    single-vector add or query (1.4 ms against 0.03 ms for an IVF add on 2 busy cores)."""
    faiss = faiss_module()
    if n_items >= 1024:
        yield
        return
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def selector(allowed: int | np.ndarray, sorted_ids: bool = False) -> tuple[Any, list[Any]]:
    """A FAISS ID selector for ``allowed`` (a row count: a prefix; or a boolean row mask) and
    the objects that must outlive its use. ``sorted_ids``: the index visits ids in increasing
    order (IVF lists), so a range can stop early."""
    faiss = faiss_module()
    if isinstance(allowed, int):
        sel = faiss.IDSelectorRange(0, allowed, sorted_ids)
        return sel, [sel]
    bits = np.packbits(allowed, bitorder="little")
    sel = faiss.IDSelectorBitmap(len(bits), faiss.swig_ptr(bits))
    return sel, [sel, bits]


def vectors_of(flat: Any, n: int) -> np.ndarray:
    """The first ``n`` vectors of an IndexFlatL2 as an (n, d) float32 view (no copy)."""
    return faiss_module().rev_swig_ptr(flat.get_xb(), n * flat.d).reshape(n, flat.d)


class VectorIndex:
    """A flat, IVF or HNSW FAISS index of ``dim``-d vectors, rows numbered in insertion order."""

    def __init__(self, dim: int, kind: str, nlist: int | None, nprobe: int, hnsw_m: int, ef_search: int) -> None:
        self.dim = dim
        self.kind = kind
        self.nlist = nlist
        self.nprobe = nprobe
        self.hnsw_m = hnsw_m
        self.ef_search = ef_search
        self.trained_at = 0  # N when the IVF was (re)trained; 0 = still exact flat
        faiss = faiss_module()
        self.index: faiss.Index = faiss.IndexHNSWFlat(dim, hnsw_m) if kind == "hnsw" else faiss.IndexFlatL2(dim)

    @property
    def ntotal(self) -> int:
        return int(self.index.ntotal)

    def add(self, x: np.ndarray) -> None:
        self.index.add(x)

    # ----------------------------------------------------------------------------- IVF
    @property
    def trained(self) -> bool:
        return self.trained_at > 0

    @property
    def current_nlist(self) -> int:
        return int(self._ivf().nlist) if self.trained else 0

    def _ivf(self) -> Any:
        return faiss_module().extract_index_ivf(self.index)

    def _target_nlist(self, n: int) -> int:
        return self.nlist if self.nlist is not None else max(1, int(round(4 * math.sqrt(n))))

    def maybe_train(self) -> None:
        """Train (or, with automatic nlist, retrain at 4x growth) the IVF when it has enough data."""
        if self.kind != "ivf":
            return
        n = self.ntotal
        if self.trained and (self.nlist is not None or n < 4 * self.trained_at):
            return
        nlist = self._target_nlist(n)
        if n < 40 * nlist:
            return
        self.train_ivf(nlist)

    def train_ivf(self, nlist: int | None = None, seed: int = 1234) -> None:
        """Build the IVF now from all vectors (k-means on a sample of 40 per list: FAISS asks for
        at least 39, and training time grows with the sample)."""
        if self.kind != "ivf":
            raise ValueError(f"train_ivf needs index='ivf', this database is {self.kind!r}")
        faiss = faiss_module()
        n = self.ntotal
        nlist = int(nlist or self._target_nlist(n))
        if n < nlist:
            raise ValueError(f"cannot train {nlist} IVF lists on {n} entries")
        x = self.vectors()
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
        self.index = ivf
        self.trained_at = n

    # ----------------------------------------------------------------------------- vectors
    def flat_storage(self) -> Any:
        """The IndexFlatL2 holding the vectors (flat, untrained IVF, HNSW storage), else None."""
        if self.kind == "hnsw":
            return faiss_module().downcast_index(self.index.storage)
        if self.trained:
            return None
        return self.index

    def stored_vectors(self) -> np.ndarray:
        """All vectors of a flat index as a view (the exact stages read them in place)."""
        return vectors_of(self.index, self.ntotal)

    def vector(self, row: int) -> np.ndarray:
        return self.index.reconstruct(int(row))

    def vectors(self) -> np.ndarray:
        """All vectors in row order, (N, dim) float32 (a copy)."""
        n = self.ntotal
        if n == 0:
            return np.zeros((0, self.dim), np.float32)
        flat = self.flat_storage()
        if flat is not None:
            return vectors_of(flat, n).copy()
        return self.index.reconstruct_n(0, n)

    # ----------------------------------------------------------------------------- search
    def approximate_search(
        self, q: np.ndarray, fetch: int, allowed: int | np.ndarray, count: int, exact_below: int
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Squared distances and rows of about the ``fetch`` nearest allowed rows from the IVF
        lists or the HNSW graph; None when the graph returned fewer (the caller then searches
        exactly). An IVF probes all its lists when ``nprobe`` of them held too few."""
        if self.kind == "ivf":
            nlist = self.current_nlist
            if count > exact_below:
                d2, rows = self._ivf_search(q, fetch, allowed, min(self.nprobe, nlist))
                if len(rows) == fetch:
                    return d2, rows
            return self._ivf_search(q, fetch, allowed, nlist)
        faiss = faiss_module()
        sel, keep = selector(allowed)
        params = faiss.SearchParametersHNSW(sel=sel, efSearch=max(self.ef_search, fetch))
        d2, rows = self.index.search(q[None], fetch, params=params)
        del keep
        ok = rows[0] >= 0
        if ok.sum() < fetch:
            return None
        return d2[0][ok], rows[0][ok]

    def _ivf_search(self, q: np.ndarray, fetch: int, allowed: int | np.ndarray, nprobe: int) -> tuple[np.ndarray, np.ndarray]:
        sel, keep = selector(allowed, sorted_ids=True)  # IVF lists hold sorted ids
        params = faiss_module().SearchParametersIVF(sel=sel, nprobe=nprobe)
        d2, rows = self.index.search(q[None], fetch, params=params)
        del keep
        ok = rows[0] >= 0
        return d2[0][ok], rows[0][ok]

    # ----------------------------------------------------------------------------- sizes and files
    def overhead_bytes(self) -> float:
        """Bytes per entry beyond the float32 vector: the HNSW graph or the IVF lists' ids,
        direct map and centroids (0 for a flat index)."""
        n = max(self.ntotal, 1)
        if self.kind == "hnsw":
            h = self.index.hnsw
            return (h.neighbors.size() * 4 + h.levels.size() * 4 + h.offsets.size() * 8) / n
        if self.trained:
            return 8.0 + 8.0 + self._ivf().nlist * self.dim * 4 / n
        return 0.0

    def header_fields(self) -> dict[str, Any]:
        return {
            "index": self.kind,
            "nlist": self.nlist,
            "nprobe": self.nprobe,
            "hnsw_m": self.hnsw_m,
            "ef_search": self.ef_search,
            "trained_at": self.trained_at,
        }

    def file_arrays(self) -> dict[str, np.ndarray]:
        """A flat (or untrained IVF) index as its raw vectors; otherwise FAISS's own
        serialisation, which keeps the graph or the lists."""
        if self.kind == "flat" or (self.kind == "ivf" and not self.trained):
            return {"descriptors": self.vectors()}
        return {"faiss_index": faiss_module().serialize_index(self.index)}

    def restore(self, serialized: np.ndarray, n: int, trained_at: int) -> None:
        """Replace the index by a deserialised FAISS index of ``n`` vectors."""
        faiss = faiss_module()
        index = faiss.deserialize_index(np.ascontiguousarray(serialized))
        if index.d != self.dim or index.ntotal != n:
            raise ValueError(f"FAISS index has dim {index.d} and {index.ntotal} vectors, expected {self.dim} and {n}")
        self.index = index
        self.trained_at = int(trained_at) if self.kind == "ivf" else 0
        if self.trained_at and not isinstance(faiss.downcast_index(index), faiss.IndexIVFFlat):
            raise ValueError("a trained IVF database must hold an IndexIVFFlat")
