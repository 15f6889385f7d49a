"""Preprocessing benchmark: the two input views on one CPU thread, numpy against torch (CPU, and
CUDA when asked for), on the real scans and on generated clouds."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mptf_ros.descriptors.projection import input_views, ndt_bev, range_image
from mptf_ros.sensors.pointcloud import load_scan
from mptf_ros.sensors.sensor_config import SensorConfig

REAL = [
    ("nuscenes", "nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"),
    ("kitti", "kitti00/velodyne/000000.bin"),
    ("nclt", "nclt/velodyne_sync/1326652795280148.bin"),
]


def synthetic_cloud(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A street-like cloud: ground ring pattern plus walls, ``n`` points within 80 m."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    elev = np.radians(rng.uniform(-25.0, 3.0, n))
    r = np.where(elev < 0, np.minimum(1.8 / np.tan(-np.minimum(elev, -1e-3)), 70.0), rng.uniform(5.0, 60.0, n))
    r = r * rng.uniform(0.98, 1.02, n)
    xyz = np.stack([r * np.cos(az), r * np.sin(az), np.where(elev < 0, -1.8, r * np.tan(elev))], axis=1)
    return xyz.astype(np.float32), rng.uniform(0, 255, n).astype(np.float32)


def _cases(data: Path, echo: Callable[[str], None]) -> list[tuple[str, SensorConfig, np.ndarray, np.ndarray]]:
    cases = []
    for fmt, rel in REAL:
        path = Path(data) / rel
        if path.exists():
            c = load_scan(path, fmt)
            cases.append((f"real {fmt}", SensorConfig.preset(fmt), c.xyz, c.intensity))
        else:
            echo(f"(skipping real {fmt}: {path} not found)")
    for n in (30_000, 120_000, 300_000):
        xyz, it = synthetic_cloud(n)
        cases.append((f"generated {n // 1000}k", SensorConfig.kitti(), xyz, it))
    return cases


def _torch_calls(xyz: np.ndarray, it: np.ndarray, cfg: SensorConfig, device: str) -> dict[str, Callable[[], object]]:
    """The torch views of one cloud on ``device``: from points already there, and (``from
    host``) from the host arrays through the descriptor's pinned upload."""
    import torch

    from mptf_ros.descriptors.device import PointUpload
    from mptf_ros.descriptors.projection_torch import input_views_torch, ndt_bev_torch, range_image_torch

    xt = torch.from_numpy(xyz).to(device)
    itt = torch.from_numpy(it).to(device)
    upload = PointUpload(device)

    def from_host() -> object:
        points = upload(xyz, it)
        return input_views_torch(points[:, :3], points[:, 3], cfg)

    return {
        "range_image": lambda: range_image_torch(xt, itt, cfg),
        "ndt_bev": lambda: ndt_bev_torch(xt, itt, cfg),
        "both": lambda: input_views_torch(xt, itt, cfg),
        "from host": from_host,
    }


def run_preprocess_bench(data: Path, repeats: int, echo: Callable[[str], None] = print, device: str = "cpu") -> list[dict]:
    """Median ms of the numpy views and of the torch views on the CPU, and with ``device`` cuda
    on the GPU too (synchronised), all on one CPU thread, the implementations taking turns."""
    import torch

    from mptf_ros.bench.timing import cuda_missing, cuda_sync, interleaved_ms, median_p95, peak_gpu_mb, reset_peak_gpu

    missing = cuda_missing(device)
    if missing:
        raise ValueError(missing)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass
    old_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    impls = ["numpy", "torch cpu"] + ([f"torch {device}"] if device.startswith("cuda") else [])
    if device.startswith("cuda"):
        echo(f"GPU: {torch.cuda.get_device_name(device)}, torch {torch.__version__}")
    echo(f"{'cloud':16s} {'points':>7s} {'views':12s} {'range_image':>11s} {'ndt_bev':>8s} {'both':>7s} {'p95':>7s} "
         f"{'from host':>9s} {'vs numpy':>8s} {'peak MB':>7s}   (median ms, one CPU thread, {repeats} interleaved runs)")
    rows = []
    try:
        for name, cfg, xyz, it in _cases(data, echo):
            fns: dict[str, Callable[[], object]] = {
                "numpy/range_image": lambda: range_image(xyz, it, cfg),
                "numpy/ndt_bev": lambda: ndt_bev(xyz, it, cfg),
                "numpy/both": lambda: input_views(xyz, it, cfg),
            }
            syncs = {}
            for impl in impls[1:]:
                dev = impl.split()[1]
                for step, fn in _torch_calls(xyz, it, cfg, dev).items():
                    fns[f"{impl}/{step}"] = fn
                    syncs[f"{impl}/{step}"] = cuda_sync(dev)
            reset_peak_gpu(device)
            times = interleaved_ms(fns, repeats, sync=syncs)
            peak = peak_gpu_mb(device)
            base = float(np.median(times["numpy/both"]))
            for impl in impls:
                med = {step: float(np.median(times[f"{impl}/{step}"])) for step in ("range_image", "ndt_bev", "both")}
                p95 = median_p95(times[f"{impl}/both"])[1]
                host = float(np.median(times[f"{impl}/from host"])) if f"{impl}/from host" in times else None
                on_gpu = impl.startswith("torch cuda")
                row = {"cloud": name, "points": len(xyz), "views": impl, "range_image_ms": med["range_image"],
                       "ndt_bev_ms": med["ndt_bev"], "both_ms": med["both"], "both_p95_ms": p95,
                       "from_host_ms": host, "peak_gpu_mb": peak if on_gpu else None}
                rows.append(row)
                echo(f"{name if impl == 'numpy' else '':16s} {len(xyz) if impl == 'numpy' else '':>7} {impl:12s} "
                     f"{med['range_image']:11.2f} {med['ndt_bev']:8.2f} {med['both']:7.2f} {p95:7.2f} "
                     f"{'-' if host is None else f'{host:.2f}':>9s} {base / med['both']:7.2f}x "
                     f"{f'{peak:.0f}' if on_gpu and peak is not None else '-':>7s}")
    finally:
        torch.set_num_threads(old_threads)
    echo("both: input_views (RIV + NDT-BEV, one shared column pass); from host: the same from host arrays "
         "(torch: through the descriptor's pinned upload); vs numpy: numpy's 'both' over this row's")
    return rows
