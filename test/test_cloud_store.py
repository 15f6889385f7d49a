"""KeyframeCloudStore: memory LRU, spill folder under the documented root, disk bound, reclaim."""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.verification.cloud_store import LOCK_NAME, KeyframeCloudStore, default_cache_root, reclaim_stale_folders


def _cloud(k: int) -> np.ndarray:
    return np.full((10, 3), k, dtype=np.float32)


def test_lru_spills_to_its_own_folder_and_reads_back(tmp_path: Path) -> None:
    store = KeyframeCloudStore(max_in_memory=2, max_on_disk=100, cache_root=tmp_path)
    for k in range(5):
        store.add(k, _cloud(k))
    assert len(store) == 5 and store.in_memory == 2 and store.on_disk == 3
    folder = store.folder
    assert folder is not None and folder.parent == tmp_path and (folder / LOCK_NAME).exists()
    assert sorted(p.name for p in folder.glob("*.npy")) == [f"keyframe_{k}.npy" for k in range(3)]
    for k in range(5):
        np.testing.assert_array_equal(store.get(k), _cloud(k))
    assert 3 in store and 99 not in store
    with pytest.raises(KeyError):
        store.get(99)
    store.close()
    assert not folder.exists()


def test_disk_use_is_bounded_and_evictions_counted(tmp_path: Path) -> None:
    store = KeyframeCloudStore(max_in_memory=1, max_on_disk=3, cache_root=tmp_path)
    for k in range(10):
        store.add(k, _cloud(k))
    assert store.in_memory == 1 and store.on_disk == 3 and store.evicted == 6
    assert len(list(store.folder.glob("*.npy"))) == 3
    assert [k for k in range(10) if k in store] == [6, 7, 8, 9]  # the oldest went first
    store.close()
    none_on_disk = KeyframeCloudStore(max_in_memory=2, max_on_disk=0, cache_root=tmp_path)
    for k in range(4):
        none_on_disk.add(k, _cloud(k))
    assert len(none_on_disk) == 2 and none_on_disk.evicted == 2 and none_on_disk.folder is None


def test_folders_of_dead_processes_are_reclaimed_at_start(tmp_path: Path) -> None:
    # A process that spilled and was killed: its folder stays, its lock is released.
    code = (
        "import sys, os, numpy as np\n"
        "from mptf_ros.verification.cloud_store import KeyframeCloudStore\n"
        "s = KeyframeCloudStore(max_in_memory=0, max_on_disk=10, cache_root=sys.argv[1])\n"
        "s.add(1, np.zeros((5, 3), np.float32))\n"
        "print(s.folder, flush=True)\n"
        "os.kill(os.getpid(), 9)\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True)
    dead = Path(out.stdout.strip())
    assert out.returncode == -9 and dead.is_dir() and list(dead.glob("*.npy"))
    # A live process holding its folder's lock keeps it.
    alive = tmp_path / "12345-live"
    alive.mkdir()
    lock = open(alive / LOCK_NAME, "wb")  # noqa: SIM115
    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"], pass_fds=(lock.fileno(),))
    lock.close()  # the child holds the lock now
    # A folder still being made (no lock file yet) is left alone unless old.
    young, old = tmp_path / "1-young", tmp_path / "2-old"
    young.mkdir()
    old.mkdir()
    long_ago = time.time() - 3600
    os.utime(old, (long_ago, long_ago))
    try:
        store = KeyframeCloudStore(cache_root=tmp_path)  # a new run starts
        assert not dead.exists() and not old.exists()
        assert alive.is_dir() and young.is_dir()
        assert reclaim_stale_folders(tmp_path) == []
        store.close()
    finally:
        holder.kill()
        holder.wait()
    assert reclaim_stale_folders(tmp_path) == [alive]


def test_default_root_follows_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("MPTF_CACHE_DIR", str(tmp_path / "mine"))
    assert default_cache_root() == tmp_path / "mine"
    monkeypatch.delenv("MPTF_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_root() == tmp_path / "xdg" / "mptf_ros" / "keyframes"
