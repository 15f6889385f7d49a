"""The design card's own commands with the real ros2 CLI: colcon build, ros2 run, ros2 launch
with a params file (checked with ros2 param get), ros2 topic echo of the loop candidates.

Needs the ros2cli and launch wheels of ../shared/ros2cli (``make install`` puts them in the
venv when that folder exists); skipped without them. Runs in the loopback-only namespace like
every ROS test, with ``--no-daemon`` wherever the verb has it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_node import Peer, wait_for
from test_recognizer import drive_clouds

REPO = Path(__file__).resolve().parents[1]
ROS2 = Path(sys.executable).parent / "ros2"
IGNORED = shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "demo_out", "__pycache__", "*.egg-info")

pytestmark = [pytest.mark.timeout(600),
              pytest.mark.skipif(not ROS2.exists(), reason="the ros2 CLI is not installed (../shared/ros2cli absent)")]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """A colcon workspace with mptf_ros built; the environment of its sourced setup.bash."""
    ws = tmp_path_factory.mktemp("ws")
    shutil.copytree(REPO, ws / "src" / "mptf_ros", ignore=IGNORED)
    bindir = Path(sys.executable).parent
    env = dict(os.environ, PATH=f"{bindir}:{os.environ.get('PATH', '')}")
    subprocess.run([sys.executable, "-m", "colcon", "build", "--base-paths", "src"], cwd=ws, env=env, check=True,
                   capture_output=True, text=True, timeout=300)
    out = subprocess.run(["bash", "-c", f"source {ws}/install/setup.bash && env -0"], env=env, check=True,
                         capture_output=True, text=True, timeout=60).stdout
    return dict(line.split("=", 1) for line in out.split("\0") if "=" in line)


def _env(workspace: dict[str, str], ros_env: dict[str, str]) -> dict[str, str]:
    keys = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR", "FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_DOMAIN_ID",
            "PYTHONUNBUFFERED", "MPTF_CACHE_DIR")
    return {**workspace, **{k: ros_env[k] for k in keys if k in ros_env}}


def ros2(env: dict[str, str], *args: str, timeout: float = 60) -> str:
    out = subprocess.run([str(ROS2), *args], env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"ros2 {' '.join(args)}: {out.stdout}{out.stderr}"
    return out.stdout


def param(env: dict[str, str], name: str, node: str = "/place_recognizer") -> str:
    """``ros2 param get NODE NAME``, retried while the node comes up."""
    deadline = time.monotonic() + 60
    while True:
        out = subprocess.run([str(ROS2), "param", "get", "--no-daemon", "--spin-time", "2", "--hide-type",
                              node, name], env=env, capture_output=True, text=True, timeout=60)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
        if time.monotonic() > deadline:
            raise AssertionError(f"ros2 param get {name}: {out.stdout}{out.stderr}")
        time.sleep(0.5)


def dump_params(env: dict[str, str], node: str = "/place_recognizer") -> dict[str, object]:
    """Every parameter of ``node`` from one ``ros2 param dump`` (one CLI start instead of one a
    name), retried while the node comes up."""
    import yaml

    deadline = time.monotonic() + 60
    while True:
        out = subprocess.run([str(ROS2), "param", "dump", "--no-daemon", "--spin-time", "2", node],
                             env=env, capture_output=True, text=True, timeout=60)
        if out.returncode == 0 and out.stdout.strip():
            dumped = yaml.safe_load(out.stdout) or {}
            values = next(iter(dumped.values()), {}).get("ros__parameters", {})
            if values:
                return values
        if time.monotonic() > deadline:
            raise AssertionError(f"ros2 param dump {node}: {out.stdout}{out.stderr}")
        time.sleep(0.5)


def start(env: dict[str, str], *args: str) -> subprocess.Popen:
    """A ``ros2`` command in a process group of its own (``ros2 run`` and ``ros2 launch`` start
    the node as a child: :func:`stop` signals the whole group)."""
    return subprocess.Popen([str(ROS2), *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
    return out


def test_ros2_pkg_and_run_with_parameters(workspace: dict[str, str], ros_env: dict[str, str]) -> None:
    env = _env(workspace, ros_env)
    executables = ros2(env, "pkg", "executables", "mptf_ros").split()
    assert {"place_recognizer", "pose_graph", "mptf"} <= set(executables)
    proc = start(env, "run", "mptf_ros", "place_recognizer", "--ros-args", "-p", "descriptor:=scan_context",
                 "-p", "top_k:=3", "-p", "verification.icp:=false")
    try:
        assert param(env, "top_k") == "3"  # the verb the README shows
        got = dump_params(env)
        assert got["descriptor"] == "scan_context"
        assert got["verification"]["icp"] is False  # ros2 param dump nests the dotted names
    finally:
        out = stop(proc)
    assert proc.returncode == 0, out


def test_ros2_launch_honours_the_params_file_and_ctrl_c_saves_the_map(workspace: dict[str, str], ros_env: dict[str, str],
                                                                     tmp_path: Path) -> None:
    """The launch file used to re-declare eight defaults and pass them after the params file,
    so a file saying sensor: kitti, descriptor: scan_context ran with nuscenes and mptf. Ctrl-C
    of ``ros2 launch`` (SIGINT to the group: launch and the node) saves the map with its clouds
    and launch exits 0; a node that fails (here a missing model) used to leave ``ros2 launch``
    exiting 0 as well: now 1."""
    from test_node_stops import map_is_whole

    env = _env(workspace, ros_env)
    params = tmp_path / "my.yaml"
    params.write_text("/**:\n  ros__parameters:\n    sensor: kitti\n    descriptor: scan_context\n    top_k: 3\n"
                      "    exclude_recent_s: 12.5\n")
    path = tmp_path / "map.mptfdb"
    proc = start(env, "launch", "mptf_ros", "place_recognizer.launch.py", f"params_file:={params}", "top_k:=4",
                 f"database_path:={path}", "save_every_n_keyframes:=0")
    peer = Peer()
    try:
        got = dump_params(env)
        assert got["sensor"] == "kitti"
        assert got["descriptor"] == "scan_context"
        assert got["exclude_recent_s"] == 12.5
        assert got["top_k"] == 4  # given on the command line: overrides the file
        assert got["cloud_topic"] == "/points"  # neither: the node's default
        wait_for(lambda: peer.clouds.get_subscription_count() > 0, 60, "the launched node", proc)
        clouds, _ = drive_clouds(laps=1, side=30.0)
        for cloud in clouds[:8]:
            peer.publish(cloud)
            time.sleep(0.5)
        time.sleep(2.0)
    finally:
        out = stop(proc)
        peer.close()
    assert proc.returncode == 0 and "saved" in out, out
    assert 6 <= map_is_whole(path) <= 8
    failed = subprocess.run([str(ROS2), "launch", "mptf_ros", "place_recognizer.launch.py", "descriptor:=mptf",
                             f"model_path:={tmp_path / 'missing.pt'}"], env=env, capture_output=True, text=True, timeout=120)
    assert failed.returncode == 1 and "missing.pt" in failed.stdout + failed.stderr, failed.stdout + failed.stderr


def test_ros2_launch_of_the_pose_graph_node(workspace: dict[str, str], ros_env: dict[str, str], tmp_path: Path) -> None:
    """pose_graph.launch.py: the installed config/pose_graph.yaml by default, a params file of
    one's own honoured as it is, and only the arguments given overriding it."""
    env = _env(workspace, ros_env)
    proc = start(env, "launch", "mptf_ros", "pose_graph.launch.py", "min_fitness:=0.5")
    try:
        got = dump_params(env, "/pose_graph")
        assert got["min_fitness"] == 0.5
        assert got["robust_kernel"] == "cauchy"  # the installed file's default
    finally:
        out = stop(proc)
    assert "process has finished cleanly" in out or proc.returncode == 0, out
    params = tmp_path / "graph.yaml"
    params.write_text("/**:\n  ros__parameters:\n    robust_kernel: huber\n    keyframe_distance: 3.0\n")
    proc = start(env, "launch", "mptf_ros", "pose_graph.launch.py", f"params_file:={params}", "keyframe_distance:=2")
    try:
        got = dump_params(env, "/pose_graph")
        assert got["robust_kernel"] == "huber"
        assert got["keyframe_distance"] == 2.0  # given on the command line: overrides the file
        assert got["odom_topic"] == "/odom"  # neither: the node's default
    finally:
        out = stop(proc)
    assert "process has finished cleanly" in out or proc.returncode == 0, out


def test_ros2_topic_echo_shows_the_loop_candidates(workspace: dict[str, str], ros_env: dict[str, str]) -> None:
    env = _env(workspace, ros_env)
    node = start(env, "run", "mptf_ros", "place_recognizer", "--ros-args", "-p", "descriptor:=scan_context",
                 "-p", "exclude_recent_s:=20.0", "-p", "exclude_recent_frames:=10")
    echo = subprocess.Popen([str(ROS2), "topic", "echo", "--no-daemon", "--once", "/mptf/loop_candidates",
                             "std_msgs/msg/Float64MultiArray", "--qos-reliability", "reliable"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    peer = Peer()
    try:
        wait_for(lambda: peer.clouds.get_subscription_count() > 0
                 and peer.node.count_subscribers("/mptf/loop_candidates") >= 2, 60, "the node and ros2 topic echo", node)
        clouds, _ = drive_clouds(laps=2, side=30.0)
        for cloud in clouds:
            if echo.poll() is not None:
                break
            peer.publish(cloud)
            time.sleep(0.1)
        out, _ = echo.communicate(timeout=60)
        assert echo.returncode == 0, out
        import yaml

        msg = yaml.safe_load(out.split("---")[0])
        dims = msg["layout"]["dim"]
        assert dims[0]["label"] == "candidates" and dims[1]["label"].startswith("query_stamp,match_stamp,query_id,match_id")
        assert len(msg["data"]) == 14 * dims[0]["size"] > 0 and np.isfinite(msg["data"][:5]).all(), out
    finally:
        if echo.poll() is None:
            echo.kill()
        stop(node)
        peer.close()
