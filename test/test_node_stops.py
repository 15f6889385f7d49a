"""Every way a user stops the node saves the whole map (database and keyframe clouds), and no
fault on the way (a dead verification worker, a second writer, a full disk, a storm of
Ctrl-Cs) leaves a map that lies. Real rclpy, the installed executable, loopback only (make
test runs the suite in its own network namespace)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_node import EXE, REPO, Peer, wait_for, wait_handled
from test_recognizer import drive_clouds

from mptf_ros.database import DescriptorDatabase
from mptf_ros.verification.cloud_store import MapClouds

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def drive():  # noqa: ANN201
    return drive_clouds(laps=2, side=30.0)


@contextlib.contextmanager
def node_in_own_group(env: dict[str, str], wrap: list[str] | None = None,
                      **params: object) -> Iterator[tuple[subprocess.Popen, Peer]]:
    """The node as a terminal starts it: in a process group of its own (with its worker), and
    a peer that has seen it subscribe. Whatever the test leaves running is killed on the way out."""
    args = [str(EXE), "--ros-args"]
    for k, v in params.items():
        args += ["-p", f"{k}:={('true' if v else 'false') if isinstance(v, bool) else v}"]
    proc = subprocess.Popen((wrap or []) + args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=REPO, start_new_session=True)
    peer = Peer()
    try:
        wait_for(lambda: peer.clouds.get_subscription_count() > 0 and peer.diag_value("clouds") == 0, 60, "the node", proc)
        yield proc, peer
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
        peer.close()


def map_is_whole(path: Path) -> int:
    """The map at ``path`` loads and has a verified cloud for every keyframe; its size."""
    db = DescriptorDatabase.load(path)
    clouds = MapClouds.open(path, db.map_id, db.clouds)
    assert sorted(clouds.entries) == sorted(int(k) for k in db.keyframe_ids), "keyframes without their cloud"
    for key in list(clouds.entries)[:3]:
        clouds.get(key)  # the bytes match the manifest
    return len(db)


def worker_pid(node_pid: int) -> int:
    """The verification worker: the node's child started by multiprocessing's spawn."""
    for child in Path(f"/proc/{node_pid}/task/{node_pid}/children").read_text().split():
        cmd = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        if "multiprocessing.spawn" in cmd and "resource_tracker" not in cmd:
            return int(child)
    raise AssertionError(f"no verification worker under pid {node_pid}")


def feed(peer: Peer, clouds: list, proc: subprocess.Popen, done: int = 0) -> int:
    for n, cloud in enumerate(clouds, start=done + 1):
        peer.publish(cloud)
        wait_handled(peer, n, proc)
    return done + len(clouds)


def test_ctrl_c_storms_a_dead_worker_and_a_second_writer(ros_env: dict[str, str], tmp_path: Path, drive) -> None:  # noqa: ANN001
    """One mapping run through the faults a user meets: the verification worker killed (out
    of memory), the save service called after it (it used to get no answer and the node
    exited 1), a second node started on the same map (the last writer used to win), and a
    Ctrl-C in the terminal, that is SIGINT to the whole process group, pressed 30 times in 3 s
    (the worker died of the first one, the clouds were not saved, a later one segfaulted)."""
    clouds, _ = drive
    path = tmp_path / "map.mptfdb"
    params = dict(descriptor="scan_context", database_path=str(path), save_every_n_keyframes=10,
                  exclude_recent_s=20.0, exclude_recent_frames=10, diagnostics_period_s=0.2)
    with node_in_own_group(ros_env, **params) as (proc, peer):
        done = feed(peer, clouds[:25], proc)
        os.kill(worker_pid(proc.pid), signal.SIGKILL)
        done = feed(peer, clouds[25:30], proc, done)
        wait_for(lambda: peer.diag_value("verification_restarts") == 1, 30, "the worker started again", proc,
                 peer.diag_state)
        reply = peer.call_save()
        assert reply.success, reply.message
        assert map_is_whole(path) == 30
        second = subprocess.run([str(EXE), "--ros-args", "-p", "descriptor:=scan_context", "-p", f"database_path:={path}"],
                                env=ros_env, capture_output=True, text=True, timeout=120, cwd=REPO)
        lines = [ln for ln in (second.stdout + second.stderr).splitlines() if ln.strip()]
        assert second.returncode == 1 and len(lines) == 1 and f"pid {proc.pid}" in lines[0], lines
        feed(peer, clouds[30:40], proc, done)
        for _ in range(30):
            os.killpg(proc.pid, signal.SIGINT)
            time.sleep(0.1)
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "saved 40 keyframes" in out, out
    assert map_is_whole(path) == 40


def test_systemd_stop_sigterm_to_the_group_saves_everything(ros_env: dict[str, str], tmp_path: Path, drive) -> None:  # noqa: ANN001
    clouds, _ = drive
    path = tmp_path / "map.mptfdb"
    with node_in_own_group(ros_env, descriptor="scan_context", database_path=str(path), save_every_n_keyframes=0,
                           diagnostics_period_s=0.2, descriptr="mptf") as (proc, peer):
        feed(peer, clouds[:12], proc)
        os.killpg(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0 and "saved 12 keyframes" in out, out
    assert map_is_whole(path) == 12
    assert "ignoring unknown parameters descriptr" in out  # a misspelt parameter is named at start


def test_a_full_disk_keeps_the_last_whole_map(ros_env: dict[str, str], tmp_path: Path, drive) -> None:  # noqa: ANN001
    """The node maps onto a small disk (a tmpfs of its own) until saves fail: each failure is
    counted, /diagnostics WARNs, the service answers with the reason and the final save fails
    with one line and exit status 1. (That the map on such a disk stays the last whole one is
    test_map_files' full-disk test: this disk goes with the node's mount namespace.)"""
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode:
        pytest.skip("no mount namespace for a small disk here (make test runs in a user namespace that allows one)")
    clouds, _ = drive
    disk = tmp_path / "disk"
    disk.mkdir()
    path = disk / "map.mptfdb"
    wrap = ["unshare", "-m", "sh", "-c", f'mount -t tmpfs -o size=1m tmpfs {disk} && exec "$0" "$@"']
    env = {**ros_env, "MPTF_CACHE_DIR": str(tmp_path / "cache")}
    with node_in_own_group(env, wrap, descriptor="scan_context", database_path=str(path), save_every_n_keyframes=4,
                           diagnostics_period_s=0.2) as (proc, peer):
        for n, cloud in enumerate(clouds, start=1):
            peer.publish(cloud)
            wait_handled(peer, n, proc)
            if peer.diag_value("save_failures") >= 2:
                break
        assert peer.diag_value("save_failures") >= 2, "the disk never filled"
        saved = peer.diag_value("saves")
        reply = peer.call_save()
        assert not reply.success and "No space left" in reply.message, reply.message
        from diagnostic_msgs.msg import DiagnosticStatus

        wait_for(lambda: peer.got["diag"][-1].status[0].level == DiagnosticStatus.WARN, 10, "WARN", proc)
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "failed" in out and "No space left" in out, out
    assert saved >= 1


def test_an_unwritable_map_path_is_refused_at_start(ros_env: dict[str, str]) -> None:
    """A map path that can never be written (its folder is a file) used to run a whole
    mission and lose it at the first save: refused at start, in one line."""
    out = subprocess.run([str(EXE), "--ros-args", "-p", "descriptor:=scan_context", "-p",
                          "database_path:=/etc/hostname/x.mptfdb"], env=ros_env, capture_output=True, text=True,
                         timeout=120, cwd=REPO)
    lines = [ln for ln in (out.stdout + out.stderr).splitlines() if ln.strip()]
    assert out.returncode == 1 and len(lines) == 1 and "/etc/hostname" in lines[0], lines
