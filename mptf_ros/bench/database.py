"""The database benchmark behind ``mptf bench database``: query latency, recall against exact search and size per entry.

Realistic vectors: base descriptors of synthetic scans (the shipped model, else an untrained
small MPTF-Net, on scans of the procedural town), each replicated with perturbations of the
spread measured between two visits of one place. Queries are fresh revisits of random places.
Recall of an approximate index = share of single queries whose top-1 equals exact search's.
"""

from __future__ import annotations

import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["realistic_vectors", "clustered_base", "synthetic_base", "run_benchmark", "HEADER", "DEFAULT_MODEL"]

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "mptf_synthetic.pt"


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def realistic_vectors(base: np.ndarray, n: int, spread: float, seed: int = 0) -> np.ndarray:
    """``n`` unit vectors: row j is place ``j % M`` of ``base`` (M, D) moved in a random tangent
    direction so that two replicas of one place lie ``spread`` apart (L2) on average."""
    b = np.asarray(base, dtype=np.float32)
    if b.ndim != 2 or len(b) == 0:
        raise ValueError(f"base must be a non-empty (M, D) array, got shape {b.shape}")
    if not 0 <= spread < math.sqrt(2):
        raise ValueError(f"spread must be in [0, sqrt(2)), got {spread}")
    b = _unit(b)
    # Two unit vectors b + t1, b + t2 (|t| = a, t1 _|_ t2 _|_ b) renormalised are
    # sqrt(2 a^2 / (1 + a^2)) apart: solve for a.
    a = math.sqrt(spread**2 / (2 - spread**2))
    rng = np.random.default_rng(seed)
    out = np.empty((n, b.shape[1]), np.float32)
    for start in range(0, n, 65536):
        rows = np.arange(start, min(n, start + 65536)) % len(b)
        centre = b[rows]
        g = rng.standard_normal(centre.shape).astype(np.float32)
        g -= np.sum(g * centre, axis=1, keepdims=True) * centre
        g *= a / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        out[start : start + len(rows)] = _unit(centre + g)
    return out


def clustered_base(places: int, dim: int, seed: int = 0, clusters: int = 32, width: float = 0.6) -> np.ndarray:
    """Random unit place descriptors grouped in ``clusters`` (places of one kind look alike)."""
    rng = np.random.default_rng(seed)
    centres = _unit(rng.standard_normal((clusters, dim)))
    which = rng.integers(0, clusters, places)
    return _unit(centres[which] + width / math.sqrt(dim) * rng.standard_normal((places, dim)))


def synthetic_base(places: int, model_path: Path, seed: int = 0, log: Any = print) -> tuple[np.ndarray, float, str]:
    """Descriptors of ``places`` keyframes of a synthetic drive and the revisit spread.

    Two drives (sessions 0 and 1: other day, direction and start; moved cars) through one town
    with ``simulate_drive``, keyframes about 5 m apart. The base is drive 0; the spread is the
    median descriptor distance between keyframes of the two drives less than 3 m apart.
    Returns (descriptors (places, D), spread, a line saying what made them).
    """
    from mptf_ros.descriptors.projection import input_views
    from mptf_ros.world import simulate_drive
    from mptf_ros.world.town import Town

    encode, sensor, what = _encoder(model_path, log)
    name = sensor.name if sensor.name in ("kitti", "nuscenes") else "nuscenes"
    stride = 5 if name == "kitti" else 10  # about 5 m between keyframes at 10 / 20 Hz
    town = Town.generate(seed)
    t0 = time.perf_counter()
    descs, xy = [], []
    for session in (0, 1):
        frames = simulate_drive(town, name, frames=places, session=session, stride=stride, traffic=False)
        descs.append(np.stack([encode(*input_views(f.xyz, f.intensity, sensor)) for f in frames]))
        xy.append(np.stack([f.pose[:2, 3] for f in frames]))
        log(f"  drive {session}: {places} keyframes encoded ({time.perf_counter() - t0:.0f} s)")
    a, b = descs
    gap = np.linalg.norm(xy[1][:, None] - xy[0][None], axis=2)
    near = gap.argmin(axis=1)
    pairs = gap[np.arange(len(near)), near] < 3.0
    if not pairs.any():
        raise RuntimeError("the two synthetic drives share no place within 3 m: no revisit spread")
    spread = float(np.median(np.linalg.norm(b[pairs] - a[near[pairs]], axis=1)))
    what += f", {int(pairs.sum())} revisit pairs"
    gaps = np.linalg.norm(a[:, None] - a[None], axis=2)[np.triu_indices(len(a), 1)]
    if len(gaps) and float(np.median(gaps)) < 0.05:
        # An untrained network maps every scan near one point: centre and rescale so the
        # places spread over the sphere, keeping the ratio of revisit spread to place gaps.
        mean = a.mean(axis=0)
        scale = float(np.median(np.linalg.norm(a - mean, axis=1)))
        log(f"notice: descriptors collapse (median place gap {np.median(gaps):.4f}); centred and scaled by 1/{scale:.4f}")
        a, spread = (a - mean) / scale, spread / scale
    return _unit(a), min(spread, 1.4), what


def _encoder(model_path: Path, log: Any) -> tuple[Any, Any, str]:
    """(riv, bev) -> descriptor function, its SensorConfig and a description line."""
    import torch

    from mptf_ros.sensors.sensor_config import SensorConfig

    if model_path.is_file():
        from mptf_ros.model import load_model

        model = load_model(model_path, "cpu")
        return (lambda r, b: np.asarray(model(r, b), np.float32)), model.sensor, f"model {model_path.name}"
    from mptf_ros.model import ModelConfig, MPTFNet

    log(f"notice: {model_path} not found: descriptors from an untrained MPTFNet(ModelConfig.small())")
    sensor = SensorConfig.nuscenes()
    torch.manual_seed(0)
    net = MPTFNet(ModelConfig.small(rows=sensor.height)).eval()

    def encode(r: np.ndarray, b: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.from_numpy(r)[None].float(), torch.from_numpy(b)[None].float())[0].numpy()

    return encode, sensor, "untrained MPTFNet(ModelConfig.small())"


def _timed_queries(db: Any, queries: np.ndarray, stamp: float) -> tuple[list[float], list[int]]:
    times, top = [], []
    for q in queries:
        t = time.perf_counter()
        m = db.query(q, stamp, k=1)
        times.append(time.perf_counter() - t)
        top.append(m[0].row if m else -1)
    return times, top


def run_benchmark(
    sizes: list[int],
    indexes: list[str],
    base: np.ndarray,
    spread: float,
    queries: int = 300,
    signature_len: int = 360,
    seed: int = 0,
    log: Any = print,
    **index_kw: Any,
) -> list[dict[str, Any]]:
    """Build each index at each size, time single queries (1 FAISS thread) and compare top-1."""
    import faiss

    from mptf_ros.database import DescriptorDatabase

    build_threads = faiss.omp_get_max_threads()
    rng = np.random.default_rng(seed + 1)
    places = rng.integers(0, len(base), queries)
    qs = realistic_vectors(base[places], queries, spread, seed + 2)
    results = []
    for n in sizes:
        x = realistic_vectors(base, n, spread, seed)
        stamps = np.arange(n, dtype=np.float64) * 0.1
        sigs = np.random.default_rng(seed).integers(0, 256, (n, signature_len), dtype=np.uint8) if signature_len else None
        poses = np.broadcast_to(np.eye(4), (n, 4, 4))
        stamp = float(stamps[-1]) + 1e3
        exact_top: list[int] | None = None
        for kind in indexes:
            faiss.omp_set_num_threads(build_threads)
            db = DescriptorDatabase(base.shape[1], index=kind, **index_kw)
            t = time.perf_counter()
            db.add_batch(x, stamps, poses=poses, signatures=sigs)
            build = time.perf_counter() - t
            faiss.omp_set_num_threads(1)
            _timed_queries(db, qs[: min(20, queries)], stamp)  # warm up
            times, top = _timed_queries(db, qs, stamp)
            if kind == "flat":
                exact_top = top
            if exact_top is None:  # no flat run at this size: exact top-1 straight from FAISS
                exact_top = _exact_top1(x, qs, db.allowed_rows(stamp))
            ms = sorted(1e3 * v for v in times)
            row = {
                "entries": n,
                "index": kind + (f"(nlist={db.current_nlist},nprobe={db.nprobe})" if kind == "ivf" and db.trained else ""),
                "build_s": build,
                "median_ms": statistics.median(ms),
                "p95_ms": ms[int(0.95 * (len(ms) - 1))],
                "recall": float(np.mean(np.asarray(top) == np.asarray(exact_top))),
                "mem_bytes": db.bytes_per_entry()["total"],
                "disk_bytes": _disk_bytes(db) if n <= 200_000 else float("nan"),
            }
            results.append(row)
            log(_fmt(row))
            del db
        del x, sigs
    faiss.omp_set_num_threads(build_threads)
    return results


def _exact_top1(x: np.ndarray, qs: np.ndarray, allowed: Any) -> list[int]:
    import faiss

    _, idx = faiss.knn(qs, np.ascontiguousarray(x[: int(allowed)]), 1)
    return [int(i) for i in idx[:, 0]]


def _disk_bytes(db: Any) -> float:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mptfdb"
        db.save(path)
        return path.stat().st_size / max(len(db), 1)


HEADER = f"{'entries':>9} {'index':<26} {'build s':>8} {'median ms':>10} {'p95 ms':>8} {'recall@1':>9} {'B/entry mem':>12} {'B/entry disk':>13}"


def _fmt(r: dict[str, Any]) -> str:
    disk = "-" if math.isnan(r["disk_bytes"]) else f"{r['disk_bytes']:.0f}"
    return (
        f"{r['entries']:>9} {r['index']:<26} {r['build_s']:>8.2f} {r['median_ms']:>10.3f} {r['p95_ms']:>8.3f} "
        f"{r['recall']:>9.4f} {r['mem_bytes']:>12.0f} {disk:>13}"
    )
