"""bench/gpu_check.sh on this machine: without CUDA it writes one JSON that says so and
exits 0; the CUDA-marked tests it runs are collected and skip here."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "gpu_check.sh"

pytestmark = pytest.mark.skipif(torch.cuda.is_available(), reason="with CUDA the script runs the full check (bench/gpu_check.sh)")


def test_gpu_check_without_cuda_writes_json_and_exits_0(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path / "out"), GPU_CHECK_NO_INSTALL="1")
    if not (REPO / ".venv" / "bin" / "python").exists():
        env["MPTF_PYTHON"] = sys.executable  # no .venv to find: name this interpreter
    proc = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    files = list((tmp_path / "out").iterdir())
    assert [f.name for f in files] == ["gpu_check.json"]
    report = json.loads(files[0].read_text())
    assert report["status"] == "no CUDA" and report["cuda"] is False
    assert report["reason"].startswith("no CUDA") and report["torch"] == torch.__version__
    assert "no GPU figure" in report["note"]


def test_the_cuda_tests_the_check_runs_are_collected_and_skip_here():
    from mptf_ros.bench.gpu_check import run_cuda_tests

    result = run_cuda_tests(timeout_s=120)
    assert result["passed"] == 0 and result["failed"] == 0 and result["skipped"] >= 10
    assert {s["test"].split("::")[0].rsplit(".", 1)[-1] for s in result["skips"]} == {"test_projection_torch", "test_device_pipeline"}
    assert all("CUDA" in s["reason"] for s in result["skips"])
    assert result["ok"] is False  # nothing passed: on a GPU machine that would be a failed check


def test_the_prepared_training_run_refuses_a_machine_without_cuda_in_one_line(tmp_path):
    """bench/gpu_train_kitti.sh (the device run for the KITTI-preset model) is valid bash and,
    without CUDA and without GPU_TRAIN_SMOKE, stops before simulating anything."""
    script = REPO / "bench" / "gpu_train_kitti.sh"
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    env = dict(os.environ, OUT=str(tmp_path / "out"), GPU_TRAIN_WORK=str(tmp_path / "work"), MPTF_PYTHON=sys.executable)
    env.pop("GPU_TRAIN_SMOKE", None)
    proc = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "no CUDA here; GPU_TRAIN_SMOKE=1 runs the few-frame check" in proc.stderr
    assert not any((tmp_path / "work").iterdir())
