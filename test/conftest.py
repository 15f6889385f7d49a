"""Shared fixtures: the real scans in ../shared/data and the loopback-only ROS guard."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.datasets.real_scans import REAL_SCANS, SHARED_DATA  # noqa: F401  (tests import SHARED_DATA from here)

REPO = Path(__file__).resolve().parents[1]
#: Free space the suite needs under the temporary folder: a whole run peaks at about 370 MB
#: (bags, maps and their clouds; a passed test's tmp_path is removed at once, setup.cfg).
TMP_SPACE_NEEDED_MB = 512


def pytest_sessionstart(session: pytest.Session) -> None:
    """One clear line on a nearly full disk, instead of a hundred tests failing with ENOSPC."""
    import shutil
    import tempfile

    free_mb = shutil.disk_usage(tempfile.gettempdir()).free / 2**20
    if free_mb < TMP_SPACE_NEEDED_MB:
        pytest.exit(f"only {free_mb:.0f} MB free under {tempfile.gettempdir()}; the tests need about "
                    f"{TMP_SPACE_NEEDED_MB} MB: free some space and run them again", returncode=3)


def real_scan_path(fmt: str) -> Path:
    """Path of the real scan of format ``fmt``; skips the test when ../shared/data is absent."""
    path = REAL_SCANS[fmt]
    if not path.exists():
        pytest.skip(f"real scan {path} not present (../shared/data absent)")
    return path


def network_is_loopback_only() -> bool:
    """True inside a network namespace whose only interface is loopback."""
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


def ate_rmse(estimate: Mapping[int, np.ndarray], truth: Mapping[int, np.ndarray], align: bool = False) -> float:
    """Absolute trajectory error: RMSE of the translation difference over the shared keys.

    ``align=False``: no alignment, both trajectories must share their frame (the graph fixes
    the first pose). ``align=True``: after the rigid (rotation + translation, no scale) fit of
    the estimate onto the truth (Kabsch/Umeyama), as ``evo_ape -a``.
    """
    keys = sorted(set(estimate) & set(truth))
    if not keys:
        raise ValueError("no shared keys between the estimate and the ground truth")
    est = np.array([estimate[k][:3, 3] for k in keys], dtype=np.float64)
    ref = np.array([truth[k][:3, 3] for k in keys], dtype=np.float64)
    if align:
        mu_e, mu_r = est.mean(axis=0), ref.mean(axis=0)
        u, _, vt = np.linalg.svd((ref - mu_r).T @ (est - mu_e))
        d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        R = u @ d @ vt
        est = (est - mu_e) @ R.T + mu_r
    diff = est - ref
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


#: The presets a tiny universal test model records as trained on: every preset the world
#: simulates but the PandarXT-32 (left out of the shipped model's training data as well).
UNIVERSAL_PRESETS = ("nuscenes", "kitti", "vlp16", "vlp32c", "hdl32e", "hdl64e", "os0_32", "os0_64", "os0_128",
                     "os1_32", "os1_64", "os1_128", "os2_32", "os2_64", "os2_128", "pandar64")


@pytest.fixture(scope="session")
def universal_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A models folder holding one tiny ``mptf_synthetic.pt`` (``ModelConfig.small``, random
    weights) in the nuScenes grid that records :data:`UNIVERSAL_PRESETS` as its trained
    sensors, as the shipped file does: point ``model.shipped._model_folders`` at it."""
    import torch

    from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript
    from mptf_ros.sensors.sensor_config import SensorConfig

    folder = tmp_path_factory.mktemp("universal_models")
    torch.manual_seed(21)
    export_torchscript(MPTFNet(ModelConfig.small(rows=32)).eval(), folder / "mptf_synthetic.pt", SensorConfig.nuscenes(),
                       half=True, trained_sensors=[SensorConfig.preset(p) for p in UNIVERSAL_PRESETS])
    return folder
