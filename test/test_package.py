"""The package builds with colcon against the ROS 2 wheels, and the core stays ROS-free."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import REPO

IGNORED = shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "*.egg-info", "__pycache__", "demo_out", "*.pt")


def test_colcon_build_installs_executables_and_data(tmp_path: Path):
    src = tmp_path / "src" / "mptf_ros"
    shutil.copytree(REPO, src, ignore=IGNORED)
    bindir = Path(sys.executable).parent
    env = dict(os.environ, PATH=f"{bindir}:{os.environ.get('PATH', '')}")
    subprocess.run(
        [sys.executable, "-m", "colcon", "--log-base", str(tmp_path / "log"), "build", "--base-paths", str(tmp_path / "src"),
         "--build-base", str(tmp_path / "build"), "--install-base", str(tmp_path / "install")],
        cwd=tmp_path, env=env, check=True, capture_output=True, text=True, timeout=300,
    )
    prefix = tmp_path / "install" / "mptf_ros"
    for exe in ("mptf", "place_recognizer", "pose_graph"):
        assert (prefix / "lib" / "mptf_ros" / exe).is_file(), exe
    share = prefix / "share" / "mptf_ros"
    assert (share / "package.xml").is_file()
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "mptf_ros").is_file()
    site = next(prefix.glob("lib/python3*/site-packages"))
    run_env = dict(env, PYTHONPATH=str(site))
    out = subprocess.run([str(prefix / "lib" / "mptf_ros" / "mptf"), "--help"], env=run_env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "Usage: mptf" in out.stdout and "bench" in out.stdout
    # Without site processing (which installs the editable finder of the dev checkout), the
    # installed copy is the one imported.
    venv_site = next(Path(sys.prefix).glob("lib/python3*/site-packages"))
    iso_env = dict(env, PYTHONPATH=f"{site}:{venv_site}")
    where = subprocess.run([sys.executable, "-S", "-c", "import mptf_ros.cli.main as m; print(m.__file__)"], env=iso_env, cwd=tmp_path,
                           capture_output=True, text=True, check=True)
    assert where.stdout.strip().startswith(str(site))


def test_mptf_help_lists_commands():
    out = subprocess.run([str(Path(sys.executable).parent / "mptf"), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for command in ("show", "bench"):
        assert command in out.stdout
