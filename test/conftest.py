"""Shared fixtures: the real scans in ../shared/data and the loopback-only ROS guard."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

REAL_SCANS = {
    "kitti": SHARED_DATA / "kitti00" / "velodyne" / "000000.bin",
    "nuscenes": SHARED_DATA / "nuscenes" / "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin",
    "nclt": SHARED_DATA / "nclt" / "velodyne_sync" / "1326652795280148.bin",
}


def real_scan_path(fmt: str) -> Path:
    """Path of the real scan of format ``fmt``; skips the test when ../shared/data is absent."""
    path = REAL_SCANS[fmt]
    if not path.exists():
        pytest.skip(f"real scan {path} not present (../shared/data absent)")
    return path


def network_is_loopback_only() -> bool:
    """True inside a network namespace whose only interface is loopback (SPEC 12)."""
    # /proc/net follows the calling process's namespace (sysfs would need a remount).
    try:
        lines = Path("/proc/net/dev").read_text().splitlines()[2:]
    except OSError:
        return False
    return sorted(line.split(":", 1)[0].strip() for line in lines) == ["lo"]


@pytest.fixture
def ros_env(tmp_path: Path) -> dict[str, str]:
    """Environment for a test that starts ROS processes: loopback-only, localhost discovery,
    the large-cloud Fast DDS profile and a private log folder. Fails outside the namespace."""
    if not network_is_loopback_only():
        pytest.fail("ROS tests must run in a loopback-only network namespace: use `make test` (unshare -rn)")
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO / "config" / "fastdds_large_clouds.xml")
    env["PYTHONUNBUFFERED"] = "1"
    # A domain of its own per pytest worker, so parallel workers never see each other's nodes.
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    env["ROS_DOMAIN_ID"] = str(40 + int(worker[2:] or 0) if worker.startswith("gw") else 40)
    keys = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR", "FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_DOMAIN_ID")
    os.environ.update({k: env[k] for k in keys})
    return env


@pytest.fixture(scope="session", autouse=True)
def keyframe_cache_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Spilled keyframe clouds of every test (and of the nodes it starts) go to a temporary
    folder, not the user's ~/.cache."""
    root = tmp_path_factory.mktemp("mptf_cache")
    os.environ["MPTF_CACHE_DIR"] = str(root)
    return root


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="module")
def one_torch_thread() -> object:
    """One intra-op torch thread for a module: on shared 2-core machines two threads mostly
    wait for each other. Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
