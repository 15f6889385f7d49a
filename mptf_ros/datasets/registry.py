"""``load_dataset(name, root, **kw) -> list[EvalSplit]``: one entry point per source, for the
``mptf train`` / ``mptf evaluate`` commands. Each source module is imported only when used.

=========== ============================================================================
name        splits (keyword arguments)
=========== ============================================================================
kitti       one causal split of a sequence (``seq="00"``, ``gap_frames=100``,
            ``positive_radius=9.0``)
nuscenes    LCPR: ``nuscenes:bs_train``, ``bs_val``, ``bs_test``, ``son_test``
            (``locations=("bs", "son")``, ``splits=None``, ``versions``, ``backend``)
nclt        database session against each query session (``db_session``: default the
            first session by name, ``query_sessions``: default all others,
            ``positive_radius``, ``db_spacing``, ``query_spacing``, ``max_gap_s``)
rosbag      one bag: its causal split (``gap_frames=100``); a folder of bags: the first
            (by name) against each other (``sensor``, ``cloud_topic``, ``odom_topic``,
            ``lidar_to_base``, ``max_gap_s``, ``positive_radius``)
synthetic   ``mptf simulate`` output: session 0 against each other session
=========== ============================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from mptf_ros.datasets.base import DatasetError, EvalSplit

__all__ = ["DATASETS", "load_dataset"]


def _kitti(root: Path, seq: str = "00", gap_frames: int = 100, positive_radius: float = 9.0, sensor: Any = None) -> list[EvalSplit]:
    from mptf_ros.datasets.kitti import kitti_protocol, load_kitti_sequence

    return [kitti_protocol(load_kitti_sequence(root, seq, sensor=sensor), gap_frames, positive_radius)]


def _nuscenes(root: Path, **kw: Any) -> list[EvalSplit]:
    from mptf_ros.datasets.nuscenes import lcpr_protocol

    return lcpr_protocol(root, **kw)


def _nclt(
    root: Path,
    db_session: str | None = None,
    query_sessions: list[str] | tuple[str, ...] | None = None,
    max_gap_s: float = 1.0,
    **kw: Any,
) -> list[EvalSplit]:
    from mptf_ros.datasets.nclt import load_nclt_session, nclt_protocol, nclt_sessions

    sessions = nclt_sessions(root)
    db_name = db_session or (sessions[0] if sessions else None)
    queries = list(query_sessions) if query_sessions is not None else [s for s in sessions if s != db_name]
    if db_name is None or not queries:
        raise DatasetError(f"{root}: the NCLT protocol needs two sessions (<date>/velodyne_sync), found {sessions}")
    db = load_nclt_session(root, db_name, max_gap_s=max_gap_s)
    return [nclt_protocol(db, load_nclt_session(root, q, max_gap_s=max_gap_s), **kw) for q in queries]


def _rosbag(
    root: Path,
    gap_frames: int = 100,
    positive_radius: float = 9.0,
    db_spacing: float | None = None,
    query_spacing: float | None = None,
    **kw: Any,
) -> list[EvalSplit]:
    from mptf_ros.datasets.rosbag import find_bags, load_rosbag_sequence
    from mptf_ros.datasets.splits import causal_split, session_split

    seqs = [load_rosbag_sequence(b, **kw) for b in find_bags(root)]
    if len(seqs) == 1:
        return [causal_split(seqs[0], gap_frames, positive_radius, name=f"rosbag:{seqs[0].name}:causal{gap_frames}")]
    return [
        session_split(seqs[0], q, positive_radius, db_spacing, query_spacing, name=f"rosbag:{seqs[0].name}->{q.name}")
        for q in seqs[1:]
    ]


def _synthetic(root: Path, **kw: Any) -> list[EvalSplit]:
    from mptf_ros.datasets.synthetic import synthetic_splits

    return synthetic_splits(root, **kw)


DATASETS: dict[str, Callable[..., list[EvalSplit]]] = {
    "kitti": _kitti,
    "nuscenes": _nuscenes,
    "nclt": _nclt,
    "rosbag": _rosbag,
    "synthetic": _synthetic,
}


def load_dataset(name: str, root: str | Path, **kw: Any) -> list[EvalSplit]:
    """The evaluation splits of dataset ``name`` under ``root`` (see the module table)."""
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; choose one of {sorted(DATASETS)}")
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{name} root {root} does not exist")
    try:
        return DATASETS[name](root, **kw)
    except TypeError as err:
        if "unexpected keyword" in str(err):
            raise ValueError(f"dataset {name!r}: {err}") from err
        raise
