"""``mptf bench model``: size, cost, latency, memory and yaw robustness of MPTF-Net.

Latency is the median of ``repeats`` timed forwards at batch 1 after warm-up, as wall time
and as process CPU time (on a shared machine the CPU time is the better estimate of what an
idle machine would give at 1 thread). "torchscript" is the path the node uses: the model
exported by ``export_torchscript`` and loaded (frozen) by ``load_model``.
"""

from __future__ import annotations

import math
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mptf_ros.descriptors.projection import input_views, rotate_z
from mptf_ros.model.config import ModelConfig
from mptf_ros.model.export import export_torchscript, load_model
from mptf_ros.model.network import MPTFNet
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "PAPER_PARAMS",
    "PAPER_LATENCY_MS",
    "count_params",
    "count_macs",
    "calibrate_batchnorm",
    "project",
    "yaw_similarities",
    "run_model_bench",
]

#: Parameter count reported in the paper.
PAPER_PARAMS = 35.83e6
#: Latency reported in the paper (RTX 4090).
PAPER_LATENCY_MS = 11.70
YAW_ANGLES_DEG = (5.0, 55.0, 110.0, 180.0, 250.0, 305.0)


def count_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(model: MPTFNet, rows: int, width: int) -> int:
    """Multiply-accumulates of one forward at batch 1 (convolutions, matrix products)."""
    from torch.utils.flop_counter import FlopCounterMode

    cfg = model.config
    riv = torch.zeros(1, cfg.riv_channels, rows, width)
    bev = torch.zeros(1, cfg.bev_channels, rows, width)
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model(riv, bev)
    return counter.get_total_flops() // 2


def project(xyz: np.ndarray, intensity: np.ndarray, sensor: SensorConfig, bev: str = "ndt") -> tuple[np.ndarray, np.ndarray]:
    """The network's two inputs for one cloud (``projection.input_views``, as the descriptor)."""
    return input_views(xyz, intensity, sensor, bev=bev)


def calibrate_batchnorm(model: MPTFNet, riv: torch.Tensor, bev: torch.Tensor) -> MPTFNet:
    """Set every BatchNorm's running statistics to those of the given batch (B >= 2), then
    return the model in eval mode. A randomly initialised network with the default statistics
    (mean 0, variance 1) maps every input to nearly the same descriptor; with calibrated
    statistics its features are normalised as in a trained network, so comparisons between
    descriptors (yaw robustness, shift tests) are informative."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for bn in norms:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average over this batch
    model.train()
    with torch.no_grad():
        model(riv, bev)
    for bn in norms:
        bn.momentum = 0.1
    return model.eval()


def _median_ms(fn: Callable[[], Any], repeats: int, warmup: int = 3, sync: Callable[[], None] | None = None) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    walls, cpus = [], []
    for _ in range(repeats):
        if sync:
            sync()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        if sync:
            sync()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return 1e3 * statistics.median(walls), 1e3 * statistics.median(cpus)


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def yaw_similarities(
    describe: Callable[[np.ndarray, np.ndarray], np.ndarray],
    xyz: np.ndarray,
    intensity: np.ndarray,
    sensor: SensorConfig,
    bev: str,
    angles_deg: tuple[float, ...] = YAW_ANGLES_DEG,
) -> dict[float, float]:
    """Cosine similarity between the descriptor of a cloud and of the same cloud rotated about
    z by each angle (projections recomputed from the rotated points)."""
    ref = describe(*project(xyz, intensity, sensor, bev))
    out = {}
    for deg in angles_deg:
        d = describe(*project(rotate_z(xyz, math.radians(deg)), intensity, sensor, bev))
        out[deg] = _cos(ref, d)
    return out


def _eager_describer(model: MPTFNet) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    def describe(riv: np.ndarray, bev: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.from_numpy(riv)[None], torch.from_numpy(bev)[None])[0].numpy()

    return describe


def run_model_bench(
    configs: list[str],
    sensor: SensorConfig,
    scan: tuple[np.ndarray, np.ndarray] | None,
    others: dict[str, tuple[np.ndarray, np.ndarray]],
    repeats: int,
    threads: list[int],
    model_path: Path | None,
    echo: Callable[[str], None] = print,
    seed: int = 0,
    device: str = "auto",
) -> dict[str, Any]:
    """Run the benchmark and print it; returns the numbers as a dict. ``device``: ``auto`` (CPU
    latency, and CUDA latency when present), ``cpu`` or ``cuda`` (that latency table only)."""
    if device not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"no CUDA: --device cuda needs a CUDA device; torch {torch.__version__} sees none")
    results: dict[str, Any] = {"sensor": sensor.name, "configs": {}}
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if scan is not None:
        inputs_np = project(scan[0], scan[1], sensor)
        echo(f"inputs: real scan projected with the {sensor.name} preset ({sensor.height}x{sensor.width})")
    else:
        inputs_np = (
            (rng.random((2, sensor.height, sensor.width)) * (rng.random((2, sensor.height, sensor.width)) > 0.5)).astype(np.float32),
            (rng.random((4, sensor.height, sensor.width)) * (rng.random((4, sensor.height, sensor.width)) > 0.8)).astype(np.float32),
        )
        echo("inputs: random sparse images (no real scan found)")
    echo("")
    echo(f"{'config':8s} {'params':>9s} {'vs paper':>8s} {'GMAC/scan':>9s} {'az stride':>9s}")
    models: dict[str, MPTFNet] = {}
    for name in configs:
        cfg = getattr(ModelConfig, name)(rows=sensor.height)
        model = MPTFNet(cfg).eval()
        models[name] = model
        n = count_params(model)
        macs = count_macs(model, sensor.height, sensor.width)
        results["configs"][name] = {"params": n, "macs": macs, "azimuth_stride": model.azimuth_stride, "latency": {}}
        echo(f"{name:8s} {n / 1e6:8.2f}M {100 * (n / PAPER_PARAMS - 1):+7.1f}% {macs / 1e9:9.2f} {model.azimuth_stride:9d}")
    echo(f"(paper: {PAPER_PARAMS / 1e6:.2f}M parameters)")

    if device != "cuda":
        _cpu_latency(models, inputs_np, sensor, repeats, threads, results, echo)
    if device != "cpu" and torch.cuda.is_available():
        riv_t = torch.from_numpy(inputs_np[0])[None]
        bev_t = torch.from_numpy(inputs_np[1])[None]
        _cuda_bench(models, riv_t, bev_t, sensor, repeats, results, echo)
    elif device != "cpu":
        echo("CUDA: not available on this machine; GPU latency not measured (target <= 4 ms; paper 11.70 ms on an RTX 4090).")

    if scan is not None:
        echo("")
        echo("Yaw robustness: cosine similarity of the descriptor of the scan and of the same scan rotated")
        echo(f"by each angle (projections recomputed). Random-initialised weights (seed {seed}), BatchNorm")
        echo("statistics calibrated on these scans, unless a model file is given. 'other' columns compare")
        echo("with different scans: the level a different place reaches. 'rel' rows: (1 - cos rotated) /")
        echo("(1 - cos other); below 1 means the rotation moves the descriptor less than a change of place.")
        header = f"{'model':24s} " + " ".join(f"{f'{a:.0f} deg':>9s}" for a in YAW_ANGLES_DEG) + "  " + " ".join(f"{k:>12s}" for k in others)
        echo(header)
        calib = [project(scan[0], scan[1], sensor)] + [project(x, i, sensor) for x, i in others.values()]
        calib += [project(rotate_z(scan[0], a), scan[1], sensor) for a in (1.0, 2.5, 4.0)]
        calib_riv = torch.from_numpy(np.stack([c[0] for c in calib]))
        calib_bev = torch.from_numpy(np.stack([c[1] for c in calib]))
        describers: dict[str, tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], str]] = {}
        for name, m in models.items():
            calibrate_batchnorm(m, calib_riv, calib_bev)
            describers[f"{name} (random init)"] = (_eager_describer(m), m.config.bev)
        if model_path is not None:
            lm = load_model(model_path, "cpu", sensor=sensor)
            describers[f"{model_path.name}"] = (lm, lm.config.bev)
        results["yaw"] = {}
        for label, (describe, bev) in describers.items():
            sims = yaw_similarities(describe, scan[0], scan[1], sensor, bev)
            ref = describe(*project(scan[0], scan[1], sensor, bev))
            other_sims = {}
            for key, (oxyz, oint) in others.items():
                d = describe(*project(oxyz, oint, sensor, bev))
                other_sims[key] = _cos(ref, d)
            results["yaw"][label] = {"rotated": sims, "other": other_sims}
            echo(f"{label:24s} " + " ".join(f"{sims[a]:9.6f}" for a in YAW_ANGLES_DEG) + "  "
                 + " ".join(f"{other_sims[k]:12.6f}" for k in others))
            if others:
                far = min(other_sims.values())
                rel = {a: (1.0 - sims[a]) / max(1.0 - far, 1e-12) for a in YAW_ANGLES_DEG}
                results["yaw"][label]["relative_to_other"] = rel
                echo(f"{'  rel':24s} " + " ".join(f"{rel[a]:9.3f}" for a in YAW_ANGLES_DEG))
    return results


def _cpu_latency(
    models: dict[str, MPTFNet], inputs_np: tuple[np.ndarray, np.ndarray], sensor: SensorConfig, repeats: int,
    threads: list[int], results: dict[str, Any], echo: Callable[[str], None],
) -> None:
    old_threads = torch.get_num_threads()
    echo("")
    echo(f"CPU latency at batch 1, median of {repeats} (wall ms / process CPU ms):")
    echo(f"{'config':8s} {'mode':12s} " + " ".join(f"{f'{t} thread' + ('s' if t > 1 else ''):>17s}" for t in threads) + f" {'max RSS MB':>10s}")
    riv_t = torch.from_numpy(inputs_np[0])[None]
    bev_t = torch.from_numpy(inputs_np[1])[None]
    with tempfile.TemporaryDirectory() as tmp:
        for name, model in models.items():
            path = export_torchscript(model, Path(tmp) / f"{name}.pt", sensor)
            loaded = load_model(path, "cpu")
            modes: dict[str, Callable[[], Any]] = {
                "eager": lambda m=model: _eager_call(m, riv_t, bev_t),
                "torchscript": lambda lm=loaded: lm.descriptors(riv_t, bev_t),
            }
            for mode, fn in modes.items():
                cells = []
                for t in threads:
                    torch.set_num_threads(t)
                    wall, cpu = _median_ms(fn, repeats)
                    results["configs"][name]["latency"][f"cpu_{mode}_{t}t"] = {"wall_ms": wall, "cpu_ms": cpu}
                    cells.append(f"{wall:8.1f} /{cpu:7.1f}")
                echo(f"{name:8s} {mode:12s} " + " ".join(f"{c:>17s}" for c in cells) + f" {_max_rss_mb():10.0f}")
            torch.set_num_threads(old_threads)
    torch.set_num_threads(old_threads)
    echo("Target: paper config, TorchScript, 2 threads <= 80 ms.")


def _eager_call(model: MPTFNet, riv: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
    with torch.inference_mode():
        return model(riv, bev)


def _cuda_bench(
    models: dict[str, MPTFNet], riv: torch.Tensor, bev: torch.Tensor, sensor: SensorConfig, repeats: int,
    results: dict[str, Any], echo: Callable[[str], None], device: str = "cuda",
) -> None:
    """Batch-1 forwards on the GPU: the TorchScript file as the descriptor's device pipeline runs it
    (strict fp32, bf16 / fp16 autocast), with torch's default TF32 convolutions, and eager
    references; median and p95 ms, peak MB, and each descriptor's L2 distance from strict fp32.
    (``device`` cpu runs the same table on the CPU, for the tests.)"""
    from mptf_ros.bench.timing import cuda_sync, interleaved_ms, median_p95, peak_gpu_mb, reset_peak_gpu
    from mptf_ros.descriptors.device import PRECISION_TOLERANCE, precision_mode

    dev = torch.device(device)
    name_of = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "the CPU"
    echo("")
    echo(f"{dev.type.upper()} latency at batch 1 on {name_of} (torch {torch.__version__}), {repeats} interleaved runs "
         "(ms; peak MB allocated by one forward; L2 of the descriptor from strict fp32):")
    echo(f"{'config':8s} {'mode':26s} {'median':>8s} {'p95':>8s} {'peak MB':>8s} {'L2 vs fp32':>10s}")
    r, b = riv.to(dev), bev.to(dev)
    sync = cuda_sync(device)
    with tempfile.TemporaryDirectory() as tmp:
        for name, model in models.items():
            m = model.to(dev)
            loaded = load_model(export_torchscript(model, Path(tmp) / f"{name}.pt", sensor), dev)

            def run(precision: str, eager: bool = False) -> torch.Tensor:
                with precision_mode(precision, dev.type):
                    return _eager_call(m, r, b) if eager else loaded.descriptors(r, b)

            def tf32() -> torch.Tensor:
                return loaded.descriptors(r, b)  # torch's defaults: cuDNN may use TF32

            cases: dict[str, Callable[[], Any]] = {
                "torchscript fp32 (strict)": lambda: run("fp32"),
                "torchscript default (tf32)": tf32,
                "torchscript autocast bf16": lambda: run("bf16"),
                "torchscript autocast fp16": lambda: run("fp16"),
                "eager fp32 (strict)": lambda: run("fp32", eager=True),
                "eager autocast fp16": lambda: run("fp16", eager=True),
            }
            times = interleaved_ms(cases, repeats, warmup=10 if dev.type == "cuda" else 1, sync={case: sync for case in cases})
            reference = run("fp32").float()
            for case, fn in cases.items():
                reset_peak_gpu(device)
                l2 = float((fn().float() - reference).norm())
                peak = peak_gpu_mb(device)
                med, p95 = median_p95(times[case])
                key = f"{dev.type}_{case.split(' (')[0].replace(' ', '_')}"
                results["configs"][name]["latency"][key] = {"wall_ms": med, "p95_ms": p95, "peak_mb": peak, "l2_vs_fp32": l2}
                echo(f"{name:8s} {case:26s} {med:8.2f} {p95:8.2f} {'-' if peak is None else f'{peak:.0f}':>8s} {l2:10.2e}")
            model.cpu()
    echo(f"Target: paper config <= 4 ms (paper: 11.70 ms on an RTX 4090). bf16 / fp16 run in the descriptor only "
         f"within L2 {PRECISION_TOLERANCE} of strict fp32.")
