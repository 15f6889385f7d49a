"""The metadata columns of a descriptor database: keyframe id, stamp, pose, yaw signature.

Rows are kept in insertion order, each column a compact numpy array: keyframe id (int64), stamp
(float64), pose (3x4 float64, created once a pose was given, NaN rows for entries without one),
yaw signature (uint8, fixed length, created once a signature was given) with a flag saying
which rows have one. The descriptors themselves live only in the FAISS index (``indexes.py``).

While stamps never decrease (one drive, or drives appended in time order) a query's exclusion
window is a suffix of rows, found by bisection (``allowed_rows`` returns a row count); otherwise
it is a boolean row mask.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["Column", "EntryStore"]


class Column:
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


def _pose_column() -> Column:
    return Column((12,), np.float64, fill=np.nan)


class EntryStore:
    """Keyframe ids, stamps, optional poses and yaw signatures in row order.

    ``check_*`` validate a batch without changing anything; ``append`` commits a checked batch.
    """

    def __init__(self) -> None:
        self.ids = Column((), np.int64)
        self.stamps = Column((), np.float64)
        self.poses: Column | None = None
        self.signatures: Column | None = None
        self.has_signature = Column((), np.bool_)
        self.monotonic = True  # stamps never decrease: the time exclusion is a row suffix
        self.ids_sorted = True  # ids strictly increase: lookup by bisection
        self._id_rows: dict[int, int] | None = None
        self.next_keyframe_id = 0

    def __len__(self) -> int:
        return self.ids.n

    @property
    def signature_len(self) -> int | None:
        """Length of the yaw signatures, None until one was added."""
        return None if self.signatures is None else self.signatures.row_shape[0]

    # ----------------------------------------------------------------------------- adding
    def check_ids(self, n: int, keyframe_ids: Any) -> np.ndarray:
        """The ids of the next ``n`` rows: the next free ones, or ``keyframe_ids`` checked."""
        if keyframe_ids is None:
            return np.arange(self.next_keyframe_id, self.next_keyframe_id + n, dtype=np.int64)
        ids = np.asarray([int(i) for i in keyframe_ids], dtype=np.int64)
        if ids.shape != (n,):
            raise ValueError(f"need one keyframe id per descriptor: {n} descriptors, {ids.size} ids")
        if len(np.unique(ids)) != n:
            raise ValueError("keyframe ids in one batch must be unique")
        existing = self.ids.data
        if len(existing) and (not self.ids_sorted or ids.min() <= existing[-1]):
            clash = np.intersect1d(ids, existing)
            if clash.size:
                raise ValueError(f"keyframe id {int(clash[0])} is already in the database")
        if (len(existing) and ids[0] <= existing[-1]) or np.any(np.diff(ids) <= 0):
            self.ids_sorted = False
        self._id_rows = None
        return ids

    @staticmethod
    def check_poses(n: int, poses: np.ndarray | None) -> np.ndarray | None:
        """``poses`` (n, 4, 4) as (n, 12) rows of their top 3x4, or None."""
        if poses is None:
            return None
        p = np.asarray(poses, dtype=np.float64)
        if p.shape != (n, 4, 4):
            raise ValueError(f"pose must be a 4x4 matrix (batch: (n, 4, 4)), got shape {p.shape[1:]}")
        if not np.isfinite(p).all():
            raise ValueError("pose contains NaN or inf")
        return p[:, :3, :].reshape(n, 12)

    def check_signatures(self, n: int, signatures: np.ndarray | None) -> np.ndarray | None:
        """``signatures`` (n, L) as uint8 rows (zero rows when None but the column exists), or None."""
        if signatures is None:
            return None if self.signatures is None else np.zeros((n, self.signatures.row_shape[0]), np.uint8)
        s = np.asarray(signatures)
        if s.ndim != 2 or s.shape[0] != n or s.shape[1] == 0:
            raise ValueError(f"signature must be a non-empty 1-D uint8 array, got shape {s.shape[1:]}")
        if s.dtype != np.uint8:
            if not np.issubdtype(s.dtype, np.integer) or s.min() < 0 or s.max() > 255:
                raise ValueError(f"signature must be uint8 (0..255), got dtype {s.dtype}")
            s = s.astype(np.uint8)
        if self.signatures is not None and s.shape[1] != self.signatures.row_shape[0]:
            raise ValueError(f"signature length {s.shape[1]} differs from this database's {self.signatures.row_shape[0]}")
        return s

    def note_stamps(self, stamps: np.ndarray) -> None:
        """Record whether the stamps of the next batch keep the stamps non-decreasing."""
        if (len(self) and stamps[0] < self.stamps.data[-1]) or (len(stamps) > 1 and np.any(np.diff(stamps) < 0)):
            self.monotonic = False

    def append(
        self,
        ids: np.ndarray,
        stamps: np.ndarray,
        pose_rows: np.ndarray | None,
        sig_rows: np.ndarray | None,
        signatures_given: bool,
    ) -> None:
        """Commit a batch checked by ``check_*`` (``sig_rows`` may be zero rows standing in for
        missing signatures: ``signatures_given`` says which)."""
        old_n, n = len(self), len(ids)
        self.ids.extend(ids)
        self.stamps.extend(stamps)
        if pose_rows is not None:
            if self.poses is None:
                self.poses = _pose_column()
                self.poses.pad_to(old_n)
            self.poses.extend(pose_rows)
        elif self.poses is not None:
            self.poses.pad_to(old_n + n)
        if sig_rows is not None:
            if self.signatures is None:
                self.signatures = Column((sig_rows.shape[1],), np.uint8)
                self.signatures.pad_to(old_n)
            self.signatures.extend(sig_rows)
            self.has_signature.extend(np.ones(n, bool) if signatures_given else np.zeros(n, bool))
        else:
            if self.signatures is not None:
                self.signatures.pad_to(old_n + n)
            self.has_signature.extend(np.zeros(n, bool))
        self.next_keyframe_id = max(self.next_keyframe_id, int(ids.max()) + 1)

    # ----------------------------------------------------------------------------- reading
    def row(self, keyframe_id: int) -> int:
        """Row of a keyframe id; KeyError when absent."""
        ids = self.ids.data
        if self.ids_sorted:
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

    def signature_at(self, r: int) -> np.ndarray | None:
        if self.signatures is None or not self.has_signature.data[r]:
            return None
        return self.signatures.data[r].copy()

    def pose_at(self, r: int) -> np.ndarray | None:
        if self.poses is None:
            return None
        p = self.poses.data[r]
        if np.isnan(p[0]):
            return None
        out = np.eye(4)
        out[:3, :] = p.reshape(3, 4)
        return out

    def allowed_rows(self, stamp_s: float, exclude_recent_s: float, exclude_recent_frames: int) -> int | np.ndarray:
        """Rows a query at ``stamp_s`` may return: a row count (a prefix) while stamps never
        decreased, else a boolean mask."""
        n = len(self)
        frames_limit = max(0, n - exclude_recent_frames)
        cutoff = float(stamp_s) - exclude_recent_s
        stamps = self.stamps.data
        if self.monotonic:
            return min(frames_limit, int(np.searchsorted(stamps, cutoff, side="right")))
        mask = stamps <= cutoff
        mask[frames_limit:] = False
        return mask

    def bytes_per_entry(self) -> float:
        """Metadata bytes per entry: id, stamp, signature flag, and pose and signature if kept."""
        size = 8.0 + 8.0 + 1.0
        if self.poses is not None:
            size += 12 * 8
        if self.signatures is not None:
            size += self.signatures.row_shape[0]
        return size

    # ----------------------------------------------------------------------------- copies and files
    def copy(self) -> EntryStore:
        """An independent store with the same rows (its ids continue from the same next id)."""
        out = EntryStore()
        out.ids.extend(self.ids.data)
        out.stamps.extend(self.stamps.data)
        if self.poses is not None:
            out.poses = _pose_column()
            out.poses.extend(self.poses.data)
        if self.signatures is not None:
            out.signatures = Column(self.signatures.row_shape, np.uint8)
            out.signatures.extend(self.signatures.data)
        out.has_signature.extend(self.has_signature.data)
        out.monotonic, out.ids_sorted = self.monotonic, self.ids_sorted
        out.next_keyframe_id = self.next_keyframe_id
        return out

    def header_fields(self) -> dict[str, Any]:
        return {"count": len(self), "next_keyframe_id": self.next_keyframe_id, "signature_len": self.signature_len}

    def file_arrays(self) -> dict[str, np.ndarray]:
        """The columns as saved, in file order (views, not copies)."""
        arrays: dict[str, np.ndarray] = {"keyframe_ids": self.ids.data, "stamps": self.stamps.data}
        if self.poses is not None:
            arrays["poses"] = self.poses.data
        if self.signatures is not None:
            arrays["signatures"] = self.signatures.data
            arrays["has_signature"] = self.has_signature.data
        return arrays

    def restore(self, arrays: dict[str, np.ndarray], n: int, signature_len: int | None, next_keyframe_id: int) -> None:
        """Fill an empty store from the arrays of a file holding ``n`` entries."""
        ids, stamps = arrays["keyframe_ids"], arrays["stamps"]
        self.ids.extend(ids)
        self.stamps.extend(stamps)
        if "poses" in arrays:
            self.poses = _pose_column()
            self.poses.extend(arrays["poses"].reshape(n, 12))
        if "signatures" in arrays:
            self.signatures = Column((int(signature_len),), np.uint8)  # type: ignore[arg-type]
            self.signatures.extend(arrays["signatures"].reshape(n, -1))
            self.has_signature.extend(arrays["has_signature"].reshape(n))
        else:
            self.has_signature.extend(np.zeros(n, bool))
        self.next_keyframe_id = int(next_keyframe_id)
        self.monotonic = bool(n < 2 or np.all(np.diff(stamps) >= 0))
        self.ids_sorted = bool(n < 2 or np.all(np.diff(ids) > 0))
        if n and self.next_keyframe_id <= int(ids.max()):
            raise ValueError("next_keyframe_id is not above the stored ids")
