"""Pipeline benchmark: per-keyframe milliseconds end to end through ``PlaceRecognizer``.

Each keyframe is a serialised PointCloud2 (the real nuScenes scan when ``../shared/data`` has
it, rotated and jittered per keyframe; otherwise a generated street cloud), decoded with
``cloud_from_msg`` and described against a database pre-filled with ``database`` entries.
The *critical path* (decode, projection, descriptor, query, insert) is what the node runs per
cloud; verification runs in its own thread and is timed apart with ``icp``: per keyframe, the
preparation of its cloud for later checks, and per candidate the GICP check, on a realistic
mix of true candidates (the scan seen again from 0-6 m away, another yaw, 70 % of its points)
and wrong ones (a quarter: other real places, the KITTI and NCLT scans). The ``mptf`` descriptor
runs the paper-size network (untrained weights: the timing does not depend on them) unless a
model file is given.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from mptf_ros.datasets.real_scans import REAL_SCANS, SHARED_DATA
from mptf_ros.bench.preprocess import synthetic_cloud
from mptf_ros.descriptors.projection import rotate_z
from mptf_ros.sensors.pointcloud import cloud_from_msg, load_scan

REAL_NUSCENES = REAL_SCANS["nuscenes"]
#: Other real places: the wrong candidates of the verification timing.
OTHER_PLACES = [(SHARED_DATA / "kitti00" / "velodyne" / f"{i:06d}.bin", "kitti") for i in (0, 5, 15)] + [
    (SHARED_DATA / "nclt" / "velodyne_sync" / "1326652795280148.bin", "nclt")]
STEPS = ("decode", "projection", "descriptor", "query", "insert")
WRONG_SHARE = 0.25


def cloud_message(xyz: np.ndarray, intensity: np.ndarray, stamp_ns: int) -> SimpleNamespace:
    """A PointCloud2-shaped object (x, y, z, intensity float32, point_step 16)."""
    n = len(xyz)
    buf = np.empty((n, 4), dtype="<f4")
    buf[:, :3], buf[:, 3] = xyz, intensity
    fields = [SimpleNamespace(name=k, offset=4 * i, datatype=7, count=1) for i, k in enumerate(("x", "y", "z", "intensity"))]
    header = SimpleNamespace(stamp=SimpleNamespace(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id="lidar")
    return SimpleNamespace(header=header, height=1, width=n, fields=fields, is_bigendian=False, point_step=16,
                           row_step=16 * n, data=buf.tobytes(), is_dense=True)


def _base_cloud() -> tuple[str, np.ndarray, np.ndarray]:
    if REAL_NUSCENES.exists():
        c = load_scan(REAL_NUSCENES, "nuscenes")
        return f"real nuScenes scan ({len(c)} points)", c.xyz, c.intensity
    xyz, it = synthetic_cloud(34_688)
    return "generated street cloud (34688 points)", xyz, it


def _prefill(rec, n: int, xyz: np.ndarray, it: np.ndarray, rng: np.random.Generator) -> None:  # noqa: ANN001
    """``n`` entries: descriptors of a few rotated scans, replicated with small perturbations."""
    from mptf_ros.sensors.pointcloud import Cloud

    base = [rec.descriptor.describe(Cloud(rotate_z(xyz, a), it)) for a in np.linspace(0, 2 * math.pi, 4, endpoint=False)]
    descs, sigs = [], []
    for i in range(n):
        d, s = base[i % len(base)]
        d = d + rng.normal(0, 0.02 * (float(np.abs(d).mean()) + 1e-6), d.shape).astype(np.float32)
        if rec.descriptor.name == "mptf":
            d /= np.linalg.norm(d)
        descs.append(d)
        sigs.append(s)
    rec.database.add_batch(np.stack(descs), np.arange(n, dtype=np.float64), signatures=np.stack(sigs))


def run_pipeline_bench(keyframes: int = 60, database: int = 2000, descriptors: list[str] | None = None,
                       model: Path | None = None, device: str = "cpu", icp: bool = False,
                       echo: Callable[[str], None] = print, network: str = "paper", cpu_threads: int = 0) -> list[dict]:
    """Time every descriptor; print one table row per descriptor (and with ``icp`` the
    verification table) and return the rows."""
    from mptf_ros.bench.timing import cuda_missing, peak_gpu_mb, reset_peak_gpu
    from mptf_ros.config import RecognizerConfig
    from mptf_ros.recognizer import PlaceRecognizer

    missing = cuda_missing(device)
    if missing:
        raise ValueError(missing)
    descriptors = descriptors or ["scan_context", "mptf"]
    label, xyz, it = _base_cloud()
    rng = np.random.default_rng(0)
    start_ns = int((database + 1000) * 1e9)
    msgs = []
    for i in range(keyframes + 3):
        moved = rotate_z(xyz, float(rng.uniform(-math.pi, math.pi))) + rng.normal(0, 0.02, xyz.shape).astype(np.float32)
        msgs.append(cloud_message(moved, it, start_ns + i * 100_000_000))
    echo(f"pipeline: {keyframes} keyframes of the {label}, database of {database} entries, "
         f"torch threads {cpu_threads or 'default'}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in descriptors:
            cfg = RecognizerConfig(descriptor=name, device=device, cpu_threads=cpu_threads, exclude_recent_s=0.0,
                                   exclude_recent_frames=0, distance_threshold=10.0, verification={"icp": False})
            what = name
            if name == "mptf":
                path = model
                if path is None:
                    import torch

                    from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript
                    from mptf_ros.sensors.sensor_config import SensorConfig

                    torch.manual_seed(0)
                    if network not in ("paper", "shipped", "small"):
                        raise ValueError(f"network must be paper, shipped or small, got {network!r}")
                    path = Path(tmp) / f"{network}.pt"
                    export_torchscript(MPTFNet(getattr(ModelConfig, network)()).eval(), path, SensorConfig.nuscenes())
                    what = f"mptf ({network} config)"
                cfg = cfg.replace(model_path=str(path))
            rec = PlaceRecognizer.from_config(cfg)
            _prefill(rec, database, xyz, it, rng)
            per_step: dict[str, list[float]] = {s: [] for s in STEPS}
            total: list[float] = []
            reset_peak_gpu(device)
            for i, msg in enumerate(msgs):
                t0 = time.perf_counter()
                cloud = cloud_from_msg(msg)
                t1 = time.perf_counter()
                rec.describe(cloud)
                t2 = time.perf_counter()
                if i < 3:  # warm-up (TorchScript profiling runs, caches)
                    continue
                per_step["decode"].append((t1 - t0) * 1e3)
                for s in STEPS[1:]:
                    per_step[s].append(rec.stats.last_ms.get(s, 0.0))
                total.append((t2 - t0) * 1e3)
            on_device = getattr(rec.descriptor, "_device_path", None) is not None
            row = {"descriptor": what, "device": str(getattr(rec.descriptor, "device", "cpu")),
                   "views": "torch" if on_device else "numpy", "peak_gpu_mb": peak_gpu_mb(device) if on_device else None,
                   "median_ms": float(np.median(total)), "p95_ms": float(np.percentile(total, 95)),
                   **{f"{s}_ms": float(np.median(v)) for s, v in per_step.items()}}
            rows.append(row)
            rec.close()
    if device.startswith("cuda"):
        import torch

        echo(f"GPU: {torch.cuda.get_device_name(device)}, torch {torch.__version__}")
    head = (f"{'descriptor':24s} {'device':6s} {'views':5s} {'median':>8s} {'p95':>8s} {'peak MB':>7s}  "
            + " ".join(f"{s:>10s}" for s in STEPS))
    echo("critical path per keyframe (what the node runs per cloud):")
    echo(head)
    for r in rows:
        peak = "-" if r["peak_gpu_mb"] is None else f"{r['peak_gpu_mb']:.0f}"
        echo(f"{r['descriptor']:24s} {r['device']:6s} {r['views']:5s} {r['median_ms']:8.2f} {r['p95_ms']:8.2f} {peak:>7s}  "
             + " ".join(f"{r[s + '_ms']:10.2f}" for s in STEPS))
    note = ("; on CUDA the kernels run asynchronously, so the projection / descriptor split is by host time (the total "
            "is exact); peak MB: GPU memory allocated by torch" if device.startswith("cuda") else "")
    echo(f"milliseconds per keyframe from the serialised PointCloud2 to its query and insert (verification apart); "
         f"step columns are medians{note}")
    if icp:
        rows.append(run_verification_bench(xyz, keyframes, rng, echo))
    return rows


def _other_places(xyz: np.ndarray) -> list[np.ndarray]:
    """Clouds of places other than ``xyz``'s: the real KITTI and NCLT scans when present."""
    places = [load_scan(p, fmt).xyz for p, fmt in OTHER_PLACES if p.exists()]
    if not places:
        from mptf_ros.bench.preprocess import synthetic_cloud

        places = [synthetic_cloud(len(xyz), seed=s)[0] for s in (11, 12, 13)]
    return places


def _seen_again(xyz: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """``xyz`` seen from another pose 0-6 m away with another yaw, 70 % of its points, 2 cm
    noise: a true candidate; returns it and the yaw that takes ``xyz`` onto it."""
    yaw = float(rng.uniform(-math.pi, math.pi))
    offset = rng.uniform(0.0, 6.0) * np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a), 0.0])
    keep = rng.random(len(xyz)) < 0.7
    moved = rotate_z(xyz[keep] - offset.astype(np.float32), yaw)
    return (moved + rng.normal(0, 0.02, moved.shape)).astype(np.float32), yaw


def run_verification_bench(xyz: np.ndarray, keyframes: int, rng: np.random.Generator,
                           echo: Callable[[str], None] = print, candidates_per_keyframe: int = 2) -> dict:
    """GICP verification as the node's verify thread runs it, with the default settings: per
    keyframe the preparation of its cloud (``Verifier.add_cloud``), per candidate the check
    from the signature yaw, a quarter of the candidates wrong."""
    from mptf_ros.config import RecognizerConfig
    from mptf_ros.descriptors.signature import azimuth_signature, yaw_from_signatures
    from mptf_ros.sensors.sensor_config import SensorConfig
    from mptf_ros.verification.verifier import Verifier

    cfg = RecognizerConfig()
    sensor = SensorConfig.nuscenes()
    verifier = Verifier.from_config(cfg.verification, sensor)
    others = _other_places(xyz)
    matches: list[tuple[int, bool, np.ndarray]] = []
    for k in range(20):  # the stored keyframes candidates point at: 10 true views, 10 other places
        true = k % 2 == 0
        cloud = _seen_again(xyz, rng)[0] if true else rotate_z(others[k % len(others)], float(rng.uniform(0, 6.3)))
        verifier.add_cloud(k, cloud)
        matches.append((k, true, azimuth_signature(cloud, sensor, width=360)))
    prepare_ms, check_ms, kinds = [], [], []
    accepted = {True: 0, False: 0}
    for i in range(keyframes):
        query, _ = _seen_again(xyz, rng)
        t0 = time.perf_counter()
        prepared = verifier.add_cloud(1000 + i, query)
        prepare_ms.append((time.perf_counter() - t0) * 1e3)
        sig = azimuth_signature(query, sensor, width=360)
        for _ in range(candidates_per_keyframe):
            wrong = rng.random() < WRONG_SHARE
            k, true, msig = matches[2 * int(rng.integers(0, 10)) + int(wrong)]
            yaw0 = yaw_from_signatures(sig, msig)
            t0 = time.perf_counter()
            result = verifier.check(prepared, k, yaw0)
            check_ms.append((time.perf_counter() - t0) * 1e3)
            kinds.append(true)
            accepted[true] += result.accepted
    verifier.close()
    kinds_a, ms = np.array(kinds), np.array(check_ms)
    row = {"descriptor": "verification", "candidates": len(ms), "wrong": int((~kinds_a).sum()),
           "check_median_ms": float(np.median(ms)), "check_p95_ms": float(np.percentile(ms, 95)),
           "true_median_ms": float(np.median(ms[kinds_a])), "wrong_median_ms": float(np.median(ms[~kinds_a])) if (~kinds_a).any() else math.nan,
           "prepare_median_ms": float(np.median(prepare_ms)), "prepare_p95_ms": float(np.percentile(prepare_ms, 95)),
           "true_accepted": accepted[True], "wrong_accepted": accepted[False]}
    echo(f"verification (verify thread, default settings): {row['candidates']} candidates, {row['wrong']} of them "
         f"wrong ({'real KITTI/NCLT scans' if OTHER_PLACES[0][0].exists() else 'generated clouds'})")
    echo(f"  per candidate: median {row['check_median_ms']:.1f} ms, p95 {row['check_p95_ms']:.1f} ms "
         f"(true {row['true_median_ms']:.1f}, wrong {row['wrong_median_ms']:.1f} ms median); accepted "
         f"{row['true_accepted']} of {len(ms) - row['wrong']} true, {row['wrong_accepted']} of {row['wrong']} wrong")
    echo(f"  per keyframe, preparing its cloud for later checks: median {row['prepare_median_ms']:.1f} ms, "
         f"p95 {row['prepare_p95_ms']:.1f} ms")
    return row
