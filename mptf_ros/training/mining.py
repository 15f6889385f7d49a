"""Which frames are positives and negatives of each other, and how training batches are drawn.

Paper rules: positives within 9 m (nuScenes) or with an OverlapNet-style range-image
overlap above 0.3 (KITTI / NCLT); negatives beyond 18 m or with overlap below that. Frames of
different worlds (two synthetic towns, two datasets) are always negatives.

A batch holds ``anchors`` frames, ``positives`` candidate positives for each, and some random
extra frames; every frame of the batch that is a negative of an anchor serves as one of its
negatives. The loss (``losses.py``) then takes the hardest positive in descriptor space and
keeps the negatives that violate the margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mptf_ros.descriptors.projection import range_image
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "range_overlap",
    "overlap_matrix",
    "MiningConfig",
    "FramePool",
    "Batch",
    "overlap_positive_lists",
]


def _range_metres(xyz: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """(H, W) range image in metres (0 = empty), depth priority as the network input; points
    beyond ``max_range`` are dropped (as OverlapNet's projection) instead of clipped."""
    xyz = xyz[np.einsum("ij,ij->i", xyz, xyz) < sensor.max_range**2]
    img = range_image(xyz, np.zeros(len(xyz), dtype=np.float32), sensor)[0]
    return img.astype(np.float64) * sensor.max_range


def range_overlap(
    xyz_query: np.ndarray,
    xyz_ref: np.ndarray,
    pose_query: np.ndarray,
    pose_ref: np.ndarray,
    sensor: SensorConfig,
    threshold: float = 1.0,
) -> float:
    """OverlapNet-style overlap of two scans from their poses (Chen et al., RSS 2020).

    The reference scan is moved into the query's sensor frame with the poses and projected to a
    range image; the overlap is the share of pixels, valid in both images, whose ranges differ
    by less than ``threshold`` metres, divided by the smaller of the two valid-pixel counts (so
    it is symmetric-ish and 1 for the same scan). Both scans in their own sensor frames, poses
    (4, 4) in one world frame.
    """
    xyz_query = np.asarray(xyz_query, dtype=np.float64)
    xyz_ref = np.asarray(xyz_ref, dtype=np.float64)
    if xyz_query.ndim != 2 or xyz_query.shape[1] != 3 or xyz_ref.ndim != 2 or xyz_ref.shape[1] != 3:
        raise ValueError(f"scans must be (N, 3), got {xyz_query.shape} and {xyz_ref.shape}")
    pose_query = np.asarray(pose_query, dtype=np.float64)
    pose_ref = np.asarray(pose_ref, dtype=np.float64)
    if pose_query.shape != (4, 4) or pose_ref.shape != (4, 4):
        raise ValueError(f"poses must be (4, 4), got {pose_query.shape} and {pose_ref.shape}")
    rel = np.linalg.inv(pose_query) @ pose_ref
    moved = xyz_ref @ rel[:3, :3].T + rel[:3, 3]
    r_query = _range_metres(xyz_query, sensor)
    r_ref = _range_metres(moved, sensor)
    valid_q = r_query > 0
    valid_r = r_ref > 0
    both = valid_q & valid_r
    denom = min(int(valid_q.sum()), int(valid_r.sum()))
    if denom == 0:
        return 0.0
    agree = np.count_nonzero(np.abs(r_query[both] - r_ref[both]) < threshold)
    return float(agree / denom)


def overlap_matrix(
    scans: list[np.ndarray],
    poses: np.ndarray,
    sensor: SensorConfig,
    pairs: np.ndarray | None = None,
    threshold: float = 1.0,
) -> np.ndarray:
    """Overlap of frame pairs: the full (F, F) matrix, or one value per row of ``pairs`` (P, 2).

    Only candidate pairs (for instance within 50 m) are worth computing on a long drive.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if len(scans) != len(poses):
        raise ValueError(f"{len(scans)} scans for {len(poses)} poses")
    if pairs is None:
        n = len(scans)
        out = np.eye(n)
        for i in range(n):
            for j in range(n):
                if i != j:
                    out[i, j] = range_overlap(scans[i], scans[j], poses[i], poses[j], sensor, threshold)
        return out
    pairs = np.asarray(pairs, dtype=np.int64)
    return np.array([range_overlap(scans[i], scans[j], poses[i], poses[j], sensor, threshold) for i, j in pairs])


def overlap_positive_lists(
    load_xyz,
    poses: np.ndarray,
    sensor: SensorConfig,
    threshold: float = 0.3,
    search_radius: float = 30.0,
    min_gap_frames: int = 0,
    progress: bool = False,
) -> list[np.ndarray]:
    """Positives by the overlap rule (KITTI / NCLT): for each frame, the frames within
    ``search_radius`` m whose :func:`range_overlap` exceeds ``threshold``. ``load_xyz(i)`` gives
    scan i as (N, 3) in its sensor frame; frames closer than ``min_gap_frames`` in index are
    skipped (0 keeps them). Overlaps are computed once per pair (the larger of both directions)."""
    from scipy.spatial import cKDTree

    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    tree = cKDTree(poses[:, :2, 3])
    pairs = tree.query_pairs(search_radius, output_type="ndarray")
    if min_gap_frames > 0 and len(pairs):
        pairs = pairs[np.abs(pairs[:, 0] - pairs[:, 1]) >= min_gap_frames]
    cache: dict[int, np.ndarray] = {}

    def xyz(i: int) -> np.ndarray:
        if i not in cache:
            if len(cache) > 256:
                cache.pop(next(iter(cache)))
            cache[i] = np.asarray(load_xyz(i))[:, :3]
        return cache[i]

    lists: list[list[int]] = [[] for _ in range(n)]
    it = pairs
    if progress:
        from tqdm import tqdm

        it = tqdm(pairs, desc="overlap", unit="pair", leave=False)
    for i, j in it:
        i, j = int(i), int(j)
        ov = max(
            range_overlap(xyz(i), xyz(j), poses[i], poses[j], sensor),
            range_overlap(xyz(j), xyz(i), poses[j], poses[i], sensor),
        )
        if ov > threshold:
            lists[i].append(j)
            lists[j].append(i)
    return [np.array(sorted(v), dtype=np.int64) for v in lists]


@dataclass(frozen=True)
class MiningConfig:
    """Batch composition and the positive / negative rules (metres, paper defaults)."""

    anchors: int = 8
    positives: int = 2
    extra_negatives: int = 8
    pos_radius: float = 9.0
    neg_radius: float = 18.0
    #: positives from the anchor's own drive must be at least this many seconds apart
    #: (0 keeps its neighbours too; other sessions of the same world always count)
    min_gap_s: float = 0.0
    #: draw every batch from one world (a town, a dataset location): its negatives are then
    #: other places of the same town, the ones a query must be told apart from
    one_world: bool = True

    def __post_init__(self) -> None:
        if self.anchors < 2 or self.positives < 1 or self.extra_negatives < 0:
            raise ValueError("need anchors >= 2, positives >= 1 and extra_negatives >= 0")
        if not 0 < self.pos_radius <= self.neg_radius:
            raise ValueError(f"need 0 < pos_radius <= neg_radius, got {self.pos_radius}, {self.neg_radius}")


@dataclass
class Batch:
    """Global frame ids of a batch and the masks the loss needs.

    ``frames`` (N,) ids into the pool; ``anchor`` (A,) and ``pos`` (A, P) index ``frames``;
    ``neg_mask`` (A, N) says which batch frames are negatives of each anchor.
    """

    frames: np.ndarray
    anchor: np.ndarray
    pos: np.ndarray
    neg_mask: np.ndarray


class FramePool:
    """All training frames of several sequences, with ground-truth positives.

    ``positions`` (F, 3) world positions, ``worlds`` (F,) world id, ``seqs`` (F,) sequence id,
    ``stamps_s`` (F,). ``positive_lists`` optionally replaces the distance rule (the overlap
    rule, see :func:`overlap_positive_lists`): then the positives of frame i are exactly
    ``positive_lists[i]`` and every other frame is a negative.
    """

    def __init__(
        self,
        positions: np.ndarray,
        worlds: np.ndarray,
        seqs: np.ndarray,
        stamps_s: np.ndarray,
        cfg: MiningConfig,
        positive_lists: list[np.ndarray] | None = None,
    ) -> None:
        from scipy.spatial import cKDTree

        self.positions = np.asarray(positions, dtype=np.float64)
        self.worlds = np.asarray(worlds, dtype=np.int64)
        self.seqs = np.asarray(seqs, dtype=np.int64)
        self.stamps_s = np.asarray(stamps_s, dtype=np.float64)
        n = len(self.positions)
        if not (self.worlds.shape == self.seqs.shape == self.stamps_s.shape == (n,)):
            raise ValueError("positions, worlds, seqs and stamps_s must describe the same frames")
        self.cfg = cfg
        self._positives: list[np.ndarray] = []
        self._explicit = positive_lists is not None
        if positive_lists is not None:
            if len(positive_lists) != n:
                raise ValueError(f"{len(positive_lists)} positive lists for {n} frames")
            self._positives = [np.unique(np.asarray(p, dtype=np.int64)) for p in positive_lists]
            self._positives = [p[p != i] for i, p in enumerate(self._positives)]
        trees = {}
        for w in np.unique(self.worlds):
            ids = np.flatnonzero(self.worlds == w)
            trees[int(w)] = (ids, cKDTree(self.positions[ids, :2]))
        for i in range(n if positive_lists is None else 0):
            ids, tree = trees[int(self.worlds[i])]
            near = ids[tree.query_ball_point(self.positions[i, :2], cfg.pos_radius)]
            near = near[near != i]
            same = self.seqs[near] == self.seqs[i]
            if cfg.min_gap_s > 0:
                far_in_time = np.abs(self.stamps_s[near] - self.stamps_s[i]) >= cfg.min_gap_s
                near = near[~same | far_in_time]
            self._positives.append(np.sort(near))
        self.anchor_ids = np.array([i for i in range(n) if len(self._positives[i])], dtype=np.int64)
        if len(self.anchor_ids) == 0:
            raise ValueError("no frame has a positive within pos_radius: nothing to train on")

    def __len__(self) -> int:
        return len(self.positions)

    def positives(self, i: int) -> np.ndarray:
        return self._positives[int(i)]

    def is_negative(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Pairwise (len(a), len(b)) mask: other world, or farther than ``neg_radius`` (with
        explicit positive lists: neither the same frame nor one of its positives)."""
        a = np.asarray(a)
        b = np.asarray(b)
        if self._explicit:
            return np.array([[bj != ai and not np.isin(bj, self._positives[ai]) for bj in b] for ai in a], dtype=bool).reshape(len(a), len(b))
        other = self.worlds[a][:, None] != self.worlds[b][None, :]
        d = np.linalg.norm(self.positions[a][:, None, :2] - self.positions[b][None, :, :2], axis=-1)
        return other | (d > self.cfg.neg_radius)

    def sample(self, rng: np.random.Generator, anchor_ids: np.ndarray | None = None) -> Batch:
        """A batch: ``anchors`` anchors spread over the pool (no two anchors positives of each
        other where avoidable), their sampled positives and random extra frames; all from one
        randomly chosen world when ``one_world``."""
        cfg = self.cfg
        pool = self.anchor_ids if anchor_ids is None else np.asarray(anchor_ids)
        frames_pool = np.arange(len(self))
        if cfg.one_world:
            w = self.worlds[pool[rng.integers(len(pool))]]
            pool = pool[self.worlds[pool] == w]
            frames_pool = np.flatnonzero(self.worlds == w)
        chosen: list[int] = []
        tries = 0
        while len(chosen) < cfg.anchors and tries < 20 * cfg.anchors:
            tries += 1
            c = int(pool[rng.integers(len(pool))])
            if chosen and not self.is_negative(np.array([c]), np.array(chosen)).all():
                continue
            chosen.append(c)
        while len(chosen) < cfg.anchors:  # a tiny pool: accept near anchors
            chosen.append(int(pool[rng.integers(len(pool))]))
        frames: list[int] = list(chosen)
        pos = np.zeros((cfg.anchors, cfg.positives), dtype=np.int64)
        for a, c in enumerate(chosen):
            cand = self._positives[c]
            pick = rng.choice(cand, size=cfg.positives, replace=len(cand) < cfg.positives)
            for p, f in enumerate(pick):
                pos[a, p] = len(frames)
                frames.append(int(f))
        if cfg.extra_negatives:
            extra = frames_pool[rng.integers(len(frames_pool), size=cfg.extra_negatives)]
            frames.extend(int(f) for f in extra)
        frames_arr = np.array(frames, dtype=np.int64)
        neg_mask = self.is_negative(np.array(chosen), frames_arr)
        return Batch(frames=frames_arr, anchor=np.arange(cfg.anchors), pos=pos, neg_mask=neg_mask)
