"""The prepared GPU check behind ``bench/gpu_check.sh``: every CUDA-marked test, the
precision of the device pipeline, and the GPU benchmarks, in one JSON file.

``python -m mptf_ros.bench.gpu_check --out FILE`` writes FILE after every section (a run cut
short still leaves what it measured) and exits 0 when every section passed or when there is no
CUDA device (the JSON says so), 1 when a section failed. Sections that need a package the
machine lacks (FAISS for the pipeline) are reported as skipped with the reason.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
CUDA_TEST_FILES = ("test/test_projection_torch.py", "test/test_device_pipeline.py")
#: The issue's GPU targets (ms): projections of the nuScenes / KITTI scan, the paper network,
#: the pipeline from a serialised PointCloud2 to candidates without GICP (median).
TARGETS_MS = {"projection_nuscenes": 0.5, "projection_kitti": 1.0, "network_paper": 4.0, "pipeline_median": 8.0}


def torch_device_type(device: str) -> str:
    return device.split(":")[0]


class _Report:
    """The JSON document, rewritten atomically after every change."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, Any] = {}

    def update(self, **items: Any) -> None:
        self.data.update(items)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(self.data, indent=2, default=_plain) + "\n")
        os.replace(tmp, self.path)


def _plain(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


def _environment() -> dict[str, Any]:
    import torch

    env: dict[str, Any] = {
        "host": platform.node(),
        "python": sys.version.split()[0],
        "executable": sys.executable,
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "numpy": np.__version__,
        "cuda": bool(torch.cuda.is_available()),
    }
    try:
        env["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                                           timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        env["git_commit"] = None
    if env["cuda"]:
        props = torch.cuda.get_device_properties(0)
        env.update(gpu=torch.cuda.get_device_name(0), gpu_memory_gb=round(props.total_memory / 2**30, 1),
                   compute_capability=f"{props.major}.{props.minor}", cudnn=torch.backends.cudnn.version())
        try:
            env["driver"] = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                                           capture_output=True, text=True, timeout=20).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            env["driver"] = None
    return env


def _missing(*modules: str) -> str | None:
    import importlib.util

    absent = [m for m in modules if importlib.util.find_spec(m) is None]
    return f"python packages missing on this machine: {', '.join(absent)}" if absent else None


def run_cuda_tests(timeout_s: float) -> dict[str, Any]:
    """Every CUDA-marked test, in a pytest subprocess; counts and the failures' first lines."""
    with tempfile.TemporaryDirectory() as tmp:
        junit = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-m", "cuda", "-q", "-p", "no:cacheprovider", f"--junitxml={junit}",
               "-o", "junit_family=xunit2", *CUDA_TEST_FILES]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired as err:
            tail = err.stdout.decode(errors="replace") if isinstance(err.stdout, bytes) else str(err.stdout or "")
            return {"ok": False, "error": f"pytest ran past {timeout_s:.0f} s", "output_tail": tail[-3000:]}
        out: dict[str, Any] = {"command": " ".join(cmd[1:]), "returncode": proc.returncode, "seconds": round(time.perf_counter() - t0, 1)}
        counts = {"passed": 0, "failed": 0, "skipped": 0}
        failures, skips = [], []
        if junit.exists():
            for case in ET.parse(junit).getroot().iter("testcase"):
                name = f"{case.get('classname', '')}::{case.get('name', '')}"
                bad = case.find("failure") if case.find("failure") is not None else case.find("error")
                skip = case.find("skipped")
                if bad is not None:
                    counts["failed"] += 1
                    message = (bad.get("message") or "").splitlines()
                    failures.append({"test": name, "message": message[0][:400] if message else ""})
                elif skip is not None:
                    counts["skipped"] += 1
                    skips.append({"test": name, "reason": (skip.get("message") or "")[:200]})
                else:
                    counts["passed"] += 1
        out.update(counts, failures=failures, skips=skips, output_tail=proc.stdout[-2000:] + proc.stderr[-1000:])
        # pytest exits 5 when nothing was collected: that is a failure of the check too.
        out["ok"] = proc.returncode == 0 and counts["passed"] > 0
        return out


def _clouds(n: int) -> list[Any]:
    """Generated street clouds, and the real scans when ../shared/data is here."""
    from mptf_ros.bench.preprocess import synthetic_cloud
    from mptf_ros.datasets.real_scans import REAL_SCANS
    from mptf_ros.sensors.pointcloud import Cloud, load_scan

    clouds = [Cloud(*synthetic_cloud(34_688, seed=s)) for s in range(n)]
    real = REAL_SCANS["nuscenes"]
    if real.exists():
        clouds.append(load_scan(real, "nuscenes"))
    return clouds


def run_precision_check(model_path: Path | None, places: int = 24, seed: int = 0, device: str = "cuda") -> dict[str, Any]:
    """GPU descriptors against the CPU path (strict fp32), and bf16 / fp16 against strict fp32:
    the largest L2 distance, and whether the top-1 of rotated, jittered queries among the
    places stays the same (exact search in numpy)."""
    from mptf_ros.descriptors.device import PRECISION_TOLERANCE
    from mptf_ros.descriptors.mptf import MptfDescriptor
    from mptf_ros.descriptors.projection import rotate_z
    from mptf_ros.sensors.pointcloud import Cloud

    path = model_path or REPO / "models" / "mptf_synthetic.pt"
    rng = np.random.default_rng(seed)
    clouds = _clouds(places)
    queries = [Cloud(rotate_z(c.xyz, float(rng.uniform(-math.pi, math.pi))) + rng.normal(0, 0.03, c.xyz.shape).astype(np.float32),
                     c.intensity) for c in clouds]
    cpu = MptfDescriptor(path, device="cpu")
    db = np.stack([cpu.describe(c)[0] for c in clouds])
    out: dict[str, Any] = {"model": path.name, "places": len(clouds), "tolerance_l2": PRECISION_TOLERANCE}
    ref_q = np.stack([cpu.describe(q)[0] for q in queries])
    ref_top1 = np.argmin(((ref_q[:, None, :] - db[None]) ** 2).sum(-1), axis=1)
    out["cpu_recall_at_1"] = float(np.mean(ref_top1 == np.arange(len(clouds))))
    for precision in ("fp32", "bf16", "fp16"):
        gpu = MptfDescriptor(path, device=device, device_pipeline=True, precision=precision)
        pipeline = gpu._device_path
        entry: dict[str, Any] = {"used": None if pipeline is None else pipeline.precision,
                                 "warmup_l2": None if pipeline is None else pipeline.precision_error}
        if pipeline is not None and pipeline.precision != precision:
            # The descriptor refused it; measure the precision anyway to say by how much.
            pipeline.precision = precision
        q = np.stack([gpu.describe(c)[0] for c in queries])
        d = np.stack([gpu.describe(c)[0] for c in clouds])
        top1 = np.argmin(((q[:, None, :] - db[None]) ** 2).sum(-1), axis=1)
        entry.update(max_l2_vs_cpu_fp32=float(np.linalg.norm(d - db, axis=1).max()),
                     max_l2_queries_vs_cpu_fp32=float(np.linalg.norm(q - ref_q, axis=1).max()),
                     top1_agreement=float(np.mean(top1 == ref_top1)))
        entry["within_tolerance"] = entry["max_l2_vs_cpu_fp32"] <= PRECISION_TOLERANCE and entry["top1_agreement"] == 1.0
        out[precision] = entry
    out["ok"] = bool(out["fp32"]["within_tolerance"])
    return out


def _capture() -> tuple[list[str], Callable[[str], None]]:
    lines: list[str] = []

    def echo(line: str = "") -> None:
        print(line, flush=True)
        lines.append(line)

    return lines, echo


def run_preprocess(repeats: int, device: str = "cuda") -> dict[str, Any]:
    from mptf_ros.bench.preprocess import run_preprocess_bench
    from mptf_ros.datasets.real_scans import SHARED_DATA

    lines, echo = _capture()
    rows = run_preprocess_bench(SHARED_DATA, repeats, echo=echo, device=device)
    return {"ok": True, "rows": rows, "table": lines}


def run_model(repeats: int, configs: tuple[str, ...] = ("paper", "shipped"), device: str = "cuda") -> dict[str, Any]:
    from mptf_ros.bench.model import _cuda_bench, run_model_bench
    from mptf_ros.sensors.sensor_config import SensorConfig

    lines, echo = _capture()
    if device == "cuda":
        results = run_model_bench(list(configs), SensorConfig.nuscenes(), None, {}, repeats, [], None, echo=echo, device="cuda")
    else:  # the dry run: the same table on the CPU
        import torch

        from mptf_ros.model import ModelConfig, MPTFNet

        sensor = SensorConfig.nuscenes()
        models = {name: MPTFNet(getattr(ModelConfig, name)()).eval() for name in configs}
        results = {"configs": {name: {"latency": {}} for name in configs}}
        _cuda_bench(models, torch.rand(1, 2, sensor.height, sensor.width), torch.rand(1, 4, sensor.height, sensor.width),
                    sensor, repeats, results, echo, device=device)
    return {"ok": True, "results": results, "table": lines}


def run_pipeline(keyframes: int, network: str = "paper", device: str = "cuda") -> dict[str, Any]:
    missing = _missing("faiss")
    if missing:
        return {"ok": None, "skipped": f"{missing} (carry the faiss-cpu wheel in .whl/, see docs/benchmarks.md, 'The GPU path')"}
    from mptf_ros.bench.pipeline import run_pipeline_bench

    lines, echo = _capture()
    rows = run_pipeline_bench(keyframes, 2000, ["mptf"], None, device, False, echo=echo, network=network)
    return {"ok": True, "rows": rows, "table": lines}


def _targets(data: dict[str, Any], device: str = "cuda") -> dict[str, Any]:
    """Each GPU target of the issue with the figure that answers it (None: not measured)."""
    found: dict[str, float | None] = dict.fromkeys(TARGETS_MS)
    for row in (data.get("preprocess") or {}).get("rows", []):
        if row["views"] == f"torch {device}":
            key = {"real nuscenes": "projection_nuscenes", "real kitti": "projection_kitti"}.get(row["cloud"])
            if key:
                found[key] = row["from_host_ms"]
    paper = ((data.get("model") or {}).get("results") or {}).get("configs", {}).get("paper", {}).get("latency", {})
    key = f"{torch_device_type(device)}_torchscript_fp32"
    if key in paper:
        found["network_paper"] = paper[key]["wall_ms"]
    for row in (data.get("pipeline") or {}).get("rows", []):
        found["pipeline_median"] = row["median_ms"]
    return {k: {"target_ms": TARGETS_MS[k], "measured_ms": v, "met": None if v is None else v <= TARGETS_MS[k]}
            for k, v in found.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--budget-s", type=float, default=270.0, help="wall-clock budget; later sections are skipped past it")
    parser.add_argument("--model", type=Path, default=None, help="model file of the precision check (default: the shipped one)")
    parser.add_argument("--dry-run-on-cpu", action="store_true",
                        help="develop the check without a GPU: every section on the CPU with tiny sizes, no test run")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    report = _Report(args.out)
    report.update(check="bench/gpu_check.sh", started=time.strftime("%Y-%m-%dT%H:%M:%S%z"), status="running")
    try:
        env = _environment()
    except ImportError as err:
        report.update(status="no torch", cuda=False, error=f"cannot import torch: {err}")
        return 0
    report.update(**env)
    dry = args.dry_run_on_cpu
    if dry:
        report.update(dry_run_on_cpu=True, note="a dry run on the CPU: these are no GPU figures")
    elif not env["cuda"]:
        from mptf_ros.bench.timing import cuda_missing

        report.update(status="no CUDA", reason=cuda_missing("cuda"), seconds=round(time.perf_counter() - t0, 1),
                      note="no GPU figure measured: run this script on a machine with a CUDA device")
        print(f"gpu_check: no CUDA on this machine; wrote {args.out}")
        return 0

    device = "cpu" if dry else "cuda"
    sections: list[tuple[str, Callable[[], dict[str, Any]], float]] = [
        ("precision", lambda: run_precision_check(args.model, places=3 if dry else 24, device=device), 30.0),
        ("preprocess", lambda: run_preprocess(repeats=2 if dry else 30, device=device), 30.0),
        ("model", lambda: run_model(repeats=2 if dry else 50, configs=("small",) if dry else ("paper", "shipped"), device=device), 40.0),
        ("pipeline", lambda: run_pipeline(keyframes=3 if dry else 100, network="small" if dry else "paper", device=device), 30.0),
    ]
    if not dry:
        sections.insert(0, ("tests", lambda: run_cuda_tests(timeout_s=max(30.0, args.budget_s * 0.4)), 0.0))
    failed = []
    for name, section, needs_s in sections:
        left = args.budget_s - (time.perf_counter() - t0)
        if left < needs_s:
            report.update(**{name: {"ok": None, "skipped": f"time budget: {left:.0f} s left, needs about {needs_s:.0f} s"}})
            continue
        print(f"gpu_check: {name} ...", flush=True)
        s0 = time.perf_counter()
        try:
            result = section()
        except Exception as err:  # a failing section is reported, the next one still runs
            result = {"ok": False, "error": f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}",
                      "traceback": traceback.format_exc()[-3000:]}
        result["seconds"] = round(time.perf_counter() - s0, 1)
        if result.get("ok") is False:
            failed.append(name)
        report.update(**{name: result})
    report.update(targets=_targets(report.data, device), failed_sections=failed, status="failed" if failed else "passed",
                  seconds=round(time.perf_counter() - t0, 1))
    print(f"gpu_check: {'failed: ' + ', '.join(failed) if failed else 'passed'}; wrote {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
