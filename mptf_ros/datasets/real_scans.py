"""Where the real LiDAR scans of the workspace lie (``../shared/data`` beside the checkout:
KITTI, nuScenes, NCLT, Ouster; its README lists them), for benchmarks and tests that run on
real scans when they are there."""

from __future__ import annotations

from pathlib import Path

__all__ = ["SHARED_DATA", "REAL_SCANS"]

#: ``../shared/data`` of the checkout (absent on a machine without the shared folder).
SHARED_DATA = Path(__file__).resolve().parents[3] / "shared" / "data"

#: One real scan per file format (``load_scan(path, fmt)``).
REAL_SCANS = {
    "kitti": SHARED_DATA / "kitti00" / "velodyne" / "000000.bin",
    "nuscenes": SHARED_DATA / "nuscenes" / "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin",
    "nclt": SHARED_DATA / "nclt" / "velodyne_sync" / "1326652795280148.bin",
}
