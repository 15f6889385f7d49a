"""Timing helpers shared by the benchmarks: interleaved runs, CUDA synchronisation, the check
that a requested device exists, peak GPU memory."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

__all__ = ["cuda_missing", "interleaved_ms", "median_p95", "cuda_sync", "peak_gpu_mb", "reset_peak_gpu"]


def cuda_missing(device: str) -> str | None:
    """``None`` when ``device`` can run on this machine, else one line saying why not."""
    if not device.startswith("cuda"):
        return None
    import torch

    if torch.cuda.is_available():
        return None
    why = "built without CUDA" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, but no device visible"
    return f"no CUDA: --device {device} needs a CUDA device; torch {torch.__version__} sees none ({why})"


def cuda_sync(device: str) -> Callable[[], None] | None:
    """The synchronisation to wrap a timed call in on ``device`` (``None`` on the CPU)."""
    if not device.startswith("cuda"):
        return None
    import torch

    return torch.cuda.synchronize


def interleaved_ms(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 1,
                   sync: dict[str, Callable[[], None] | None] | None = None) -> dict[str, list[float]]:
    """Milliseconds of each call, ``repeats`` times, the calls taking turns so that a drift of
    the host's speed hits all alike. ``sync[name]`` (CUDA) runs before and after each timing."""
    sync = sync or {}
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            done = sync.get(name)
            if done:
                done()
            t0 = time.perf_counter()
            fn()
            if done:
                done()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return times


def median_p95(times: list[float]) -> tuple[float, float]:
    return float(np.median(times)), float(np.percentile(times, 95))


def reset_peak_gpu(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.reset_peak_memory_stats(device)


def peak_gpu_mb(device: str) -> float | None:
    """Peak memory allocated by torch on ``device`` since the last reset (MB), ``None`` off CUDA."""
    if not device.startswith("cuda"):
        return None
    import torch

    return torch.cuda.max_memory_allocated(device) / 2**20
