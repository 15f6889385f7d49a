"""The per-keyframe device path of the ``mptf`` descriptor (the GPU path of the design card).

One cloud goes through one copy and one device: its points are written into a pinned host
buffer and copied to the device once, both views and the azimuth signature are computed there
by ``mptf_ros.descriptors.projection_torch``, the TorchScript network runs on them, and only the descriptor
and the signature come back to the host (for FAISS). Warm-up passes at start make the first real
cloud as fast as the rest. Any CUDA error or out-of-memory becomes one :class:`DeviceError`,
on which the descriptor falls back to the CPU.

Precision: ``fp32`` by default, strict (no TF32 in cuDNN's convolutions). ``bf16`` or ``fp16``
run the network under ``torch.autocast`` only when, at start, the descriptor of the warm-up
cloud stays within ``PRECISION_TOLERANCE`` (L2 between unit descriptors) of the fp32
descriptor; otherwise the pipeline logs one line and runs fp32.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mptf_ros.descriptors.projection_torch import azimuth_signature_torch, input_views_torch
from mptf_ros.model.export import LoadedModel
from mptf_ros.sensors.pointcloud import Cloud
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "DeviceError",
    "DeviceInputs",
    "DevicePipeline",
    "PointUpload",
    "precision_mode",
    "PRECISIONS",
    "PRECISION_TOLERANCE",
    "warmup_cloud",
]

log = logging.getLogger(__name__)

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
#: Largest L2 distance between the reduced-precision and the fp32 unit descriptor accepted for
#: bf16 / fp16: about 1 % of the descriptor's default distance threshold (0.8), a fifth of the
#: 0.06 spread of a query's 25 nearest places before whitening (models/README.md).
PRECISION_TOLERANCE = 0.01
#: Warm-up forwards at start: TorchScript's profiling executor specialises on the second call.
WARMUP_PASSES = 2
#: Points the pinned staging buffer holds before it grows (an OS2-128 frame: 128 x 1024).
PINNED_POINTS = 1 << 17


class DeviceError(RuntimeError):
    """The device failed (CUDA error, out of memory): the descriptor falls back to the CPU."""


@dataclass
class DeviceInputs:
    """The inputs of one cloud on the device; ``cloud`` stays for a CPU retry."""

    riv: torch.Tensor
    bev: torch.Tensor
    signature: torch.Tensor
    cloud: Cloud


def warmup_cloud(n: int = 30_000, seed: int = 0) -> Cloud:
    """A deterministic street-like cloud (ground ring, walls) for warm-up and checks."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-math.pi, math.pi, n)
    ground = rng.random(n) < 0.6
    r = np.where(ground, rng.uniform(2.0, 40.0, n), rng.uniform(5.0, 60.0, n))
    z = np.where(ground, -1.8 + rng.normal(0.0, 0.03, n), rng.uniform(-1.8, 8.0, n))
    xyz = np.stack([r * np.cos(az), r * np.sin(az), z], axis=1).astype(np.float32)
    return Cloud(xyz, rng.uniform(0.0, 255.0, n).astype(np.float32))


@contextmanager
def _device_errors(what: str) -> Iterator[None]:
    """Any torch runtime failure (CUDA error, out of memory, a TorchScript error raised by
    one) as one :class:`DeviceError` line."""
    try:
        yield
    except DeviceError:
        raise
    except RuntimeError as err:
        lines = str(err).strip().splitlines()
        raise DeviceError(f"{what} failed: {type(err).__name__}: {lines[0] if lines else ''}") from err


@contextmanager
def _strict_fp32() -> Iterator[None]:
    """IEEE fp32 convolutions: cuDNN would use TF32 (a 10-bit mantissa) on Ampere and newer
    GPUs by default, which is a reduced precision of its own."""
    old = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32 = old


def precision_mode(precision: str, device_type: str) -> Any:
    """The context the network runs in: strict fp32, or autocast to bf16 / fp16."""
    dtype = PRECISIONS[precision]
    return torch.autocast(device_type, dtype=dtype) if dtype is not None else _strict_fp32()


class PointUpload:
    """Host points to one ``(N, 4)`` float32 device tensor ``[x, y, z, intensity]``: on CUDA
    through a pinned staging buffer reused from cloud to cloud (one asynchronous copy), elsewhere
    a plain copy."""

    def __init__(self, device: torch.device | str) -> None:
        self.device = torch.device(device)
        self._pinned: torch.Tensor | None = None
        self._copied: Any = None  # CUDA event: the last copy out of the buffer is done
        self._lock = threading.Lock()  # one buffer: one cloud at a time goes through it

    def __call__(self, xyz: np.ndarray, intensity: np.ndarray) -> torch.Tensor:
        if self.device.type != "cuda":
            return torch.from_numpy(np.concatenate([xyz, intensity[:, None]], axis=1).astype(np.float32, copy=False))
        with self._lock:
            return self._copy(xyz, intensity)

    def _copy(self, xyz: np.ndarray, intensity: np.ndarray) -> torch.Tensor:
        n = len(xyz)
        if self._copied is not None:
            self._copied.synchronize()  # the previous cloud has left the buffer
        if self._pinned is None or self._pinned.shape[0] < n:
            size = max(n, PINNED_POINTS, 0 if self._pinned is None else self._pinned.shape[0] * 3 // 2)
            self._pinned = torch.empty((size, 4), dtype=torch.float32, pin_memory=True)
        staging = self._pinned.numpy()
        staging[:n, :3] = xyz
        staging[:n, 3] = intensity
        points = self._pinned[:n].to(self.device, non_blocking=True)
        self._copied = torch.cuda.current_stream(self.device).record_event()
        return points


class DevicePipeline:
    """Cloud -> device views -> TorchScript network -> host descriptor, on ``model.device``.

    ``model`` is a ``LoadedModel`` already on the device; ``signature_width`` the descriptor's
    yaw signature width; ``sensor`` the projection grid (default the model's own); ``precision`` one of ``PRECISIONS``; ``tolerance`` the largest L2
    deviation from fp32 a reduced precision may show on the warm-up cloud.
    """

    def __init__(self, model: LoadedModel, signature_width: int, precision: str = "fp32",
                 tolerance: float = PRECISION_TOLERANCE, warmup: int = WARMUP_PASSES,
                 sensor: SensorConfig | None = None) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        self.model = model
        #: the projection grid: the model's, with the clouds' intensity units (projection_sensor)
        self.sensor = sensor or model.sensor
        self.device = torch.device(model.device)
        self.signature_width = int(signature_width)
        self.bev = model.config.bev
        self.precision = "fp32"
        #: L2 distance between the reduced-precision and fp32 descriptors of the warm-up cloud
        self.precision_error: float | None = None
        self._upload = PointUpload(self.device)
        try:
            self._warm_up(warmup_cloud(), precision, tolerance, warmup)
        except DeviceError as err:
            raise DeviceError(f"warm-up: {err}") from err

    def _warm_up(self, cloud: Cloud, precision: str, tolerance: float, passes: int) -> None:
        """Run the synthetic cloud through the pipeline; with a reduced precision, keep it only
        when its descriptor stays within ``tolerance`` of the fp32 one."""
        for _ in range(max(1, passes)):
            reference = self.embed(self.project(cloud))[0]
        if precision == "fp32":
            return
        self.precision = precision
        try:
            for _ in range(max(1, passes)):
                reduced = self.embed(self.project(cloud))[0]
        except DeviceError as err:  # the reduced precision itself failed: fp32 still works
            log.warning("mptf descriptor: %s failed on the warm-up cloud (%s): running fp32", precision, err)
            self.precision = "fp32"
            self.embed(self.project(cloud))  # a device broken by the failure shows here, as a DeviceError
            return
        self.precision_error = float(np.linalg.norm(reduced.astype(np.float64) - reference))
        if not self.precision_error <= tolerance:
            log.warning("mptf descriptor: %s descriptor is %.4f from fp32 on the warm-up cloud (tolerance %g): "
                        "running fp32", precision, self.precision_error, tolerance)
            self.precision = "fp32"

    def project(self, cloud: Cloud) -> DeviceInputs:
        """Both views and the yaw signature of ``cloud``, on the device."""
        with _device_errors("projection"), torch.inference_mode():
            points = self._upload(cloud.xyz, cloud.intensity)
            xyz, intensity = points[:, :3], points[:, 3]
            riv, bev = input_views_torch(xyz, intensity, self.sensor, bev=self.bev)
            sig = azimuth_signature_torch(xyz, self.sensor, self.signature_width)
            return DeviceInputs(riv, bev, sig, cloud)

    def embed(self, inputs: DeviceInputs) -> tuple[np.ndarray, np.ndarray]:
        """``(descriptor float32 (D,), signature uint8 (W,))`` on the host."""
        with _device_errors("network"), torch.inference_mode():
            with precision_mode(self.precision, self.device.type):
                desc = self.model.module(inputs.riv[None], inputs.bev[None])[0]
            return desc.float().cpu().numpy(), inputs.signature.cpu().numpy()
