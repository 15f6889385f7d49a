#!/usr/bin/env python3
"""Run MapClosures (PRBonn, ICRA 2024) on a KITTI-format drive and write its closures per frame,
so that ``mptf evaluate --route-drive DRIVE --closures closures.csv`` grades them with the same
protocol as mptf (mptf_ros/evaluation/route_drive.py). Not part of the package: MapClosures and
KISS-ICP are not dependencies of mptf_ros; run this in a scratch venv (README "Route-drive
evaluation"):

    python3.11 -m venv /tmp/mapclosures_venv
    /tmp/mapclosures_venv/bin/pip install map-closures==2.2.0 kiss-icp==1.3.0
    /tmp/mapclosures_venv/bin/python bench/mapclosures_compare.py /tmp/rd/tour3101/session_0 --out /tmp/rd/mapclosures
    .venv/bin/mptf evaluate --route-drive /tmp/rd/tour3101/session_0 --closures /tmp/rd/mapclosures/closures.csv --out /tmp/rd/mapclosures/grade

The drive runs through map_closures.pipeline.MapClosurePipeline as its own CLI
(``map_closure_pipeline``) runs it: KISS-ICP odometry, local maps closed every 100 m of
travel, density-map closures between local maps with more than ``inliers_threshold``
inliers. MapClosures closes *local maps*; the protocol grades *frames*. Each closure (reference
map R, query map Q, relative pose) is read as a claim for every scan q of Q: q's position in
R's frame follows from q's odometry pose in Q's frame and the closure's pose (which maps the
reference map's frame into the query map's: its inverse carries Q into R), and q's match is the
scan of R, at least 30 s older than q, nearest to that claimed position, kept when it lies
within ``--claim-radius`` metres (the protocol's 9 m) of it by MapClosures' own odometry. No
ground truth enters the claims. Points within 1 m (the nuScenes car's own roof) are dropped,
as mptf's projections drop them.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np


class KittiDrive:
    """A KITTI-format session (velodyne/*.bin float32 x y z i, times.txt) as the
    MapClosurePipeline's dataset: ``scan[i] -> (points (N, 3) float64, per-point times)``."""

    def __init__(self, folder: Path, min_range: float) -> None:
        self.data_dir = str(folder)
        self.sequence_id = folder.parent.name + "_" + folder.name
        self.scans = sorted((folder / "velodyne").glob("*.bin"))
        if not self.scans:
            raise SystemExit(f"error: {folder}/velodyne holds no .bin scans")
        times = folder / "times.txt"
        self.stamps = np.loadtxt(times, ndmin=1) if times.exists() else np.arange(len(self.scans)) * 0.1
        self.min_range = min_range

    def __len__(self) -> int:
        return len(self.scans)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        pts = np.fromfile(self.scans[i], dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        pts = pts[np.linalg.norm(pts, axis=1) >= self.min_range]
        return pts, np.array([])


def frame_claims(odom: np.ndarray, stamps: np.ndarray, closures: list[np.ndarray], ranges: list[list[int]],
                 claim_radius: float, min_gap_s: float) -> list[tuple[int, int, float]]:
    """(query scan, match scan, claimed distance) for every scan of every closure's query map."""
    out: list[tuple[int, int, float]] = []
    for c in closures:
        ref, query, pose = int(c[0]), int(c[1]), np.asarray(c[2:], dtype=np.float64).reshape(4, 4)
        query_to_ref = np.linalg.inv(pose)  # the closure's pose is T_query_ref
        r0, r1 = ranges[ref]
        q0, q1 = ranges[query]
        # a local map's frame is the odometry pose of its first scan (MapClosurePipeline)
        ref_frame, query_frame = odom[r0], odom[q0]
        ref_xyz = (np.linalg.inv(ref_frame) @ odom[r0:r1])[:, :3, 3]
        for q in range(q0, q1):
            claimed = (query_to_ref @ np.linalg.inv(query_frame) @ odom[q])[:3, 3]
            older = stamps[q] - stamps[r0:r1] >= min_gap_s
            if not older.any():
                continue
            d = np.where(older, np.linalg.norm(ref_xyz - claimed, axis=1), np.inf)
            j = int(np.argmin(d))
            if d[j] <= claim_radius:
                out.append((q, r0 + j, float(d[j])))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("drive", type=Path, help="KITTI-format session folder (mptf simulate --format kitti)")
    ap.add_argument("--out", type=Path, required=True, help="results folder: closures.csv, map_closures.json, MapClosures' own files")
    ap.add_argument("--claim-radius", type=float, default=9.0, help="metres; a scan's claim must lie this close to a scan of the reference map")
    ap.add_argument("--min-gap-s", type=float, default=30.0, help="matches must be this much older than the query (the protocol's gap)")
    ap.add_argument("--min-range", type=float, default=1.0, help="drop points closer than this (m)")
    ap.add_argument("--from-results", action="store_true", help="only redo the per-scan claims from a previous run's files in --out")
    args = ap.parse_args()

    drive = KittiDrive(args.drive, args.min_range)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.from_results:
        prev = json.loads((args.out / "map_closures.json").read_text())
        odom = np.tile(np.eye(4), (len(drive), 1, 1))
        odom[:, :3] = np.loadtxt(args.out / "kiss_poses_kitti.txt").reshape(-1, 3, 4)
        closures = [np.asarray(c, dtype=np.float64) for c in prev["closures_with_pose"]]
        ranges, seconds = prev["local_map_scan_ranges"], prev["seconds"]
    else:
        from map_closures.pipeline import MapClosurePipeline

        t0 = time.perf_counter()
        pipeline = MapClosurePipeline(drive, config_path=None, results_dir=args.out, eval=False, vis=False)
        pipeline.run()
        seconds = time.perf_counter() - t0
        odom = pipeline.odom_poses
        closures = [np.asarray(c) for c in pipeline.data.closures]
        ranges = [list(map(int, r)) for r in pipeline.data.local_maps_scan_index_range]
    claims = frame_claims(odom, drive.stamps, closures, ranges, args.claim_radius, args.min_gap_s)
    claims.sort(key=lambda t: (t[0], t[2]))  # per query scan, the nearest claim first
    with (args.out / "closures.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["query_frame", "match_frame", "claimed_distance_m"])
        for q, m, d in claims:
            w.writerow([q, m, f"{d:.3f}"])
    np.savetxt(args.out / "kiss_poses_kitti.txt", odom[:, :3].reshape(-1, 12))
    summary = {"drive": str(args.drive), "scans": len(drive), "local_maps": len(ranges), "map_closures": len(closures),
               "frame_claims": len({q for q, _, _ in claims}), "seconds": round(seconds, 1),
               "closures": [[int(c[0]), int(c[1])] for c in closures], "local_map_scan_ranges": ranges,
               "closures_with_pose": [[float(v) for v in c] for c in closures]}
    (args.out / "map_closures.json").write_text(json.dumps(summary, indent=1))
    print(f"MapClosures: {len(ranges)} local maps, {len(closures)} map closures, {summary['frame_claims']} query scans "
          f"with a claim, {seconds:.0f} s -> {args.out / 'closures.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
