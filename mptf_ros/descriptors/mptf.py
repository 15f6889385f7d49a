"""The ``mptf`` descriptor: the TorchScript MPTF-Net (CUDA when present, else CPU).

The distance is the L2 distance between unit vectors found by FAISS; the yaw comes from the
azimuth signatures (:func:`~mptf_ros.descriptors.signature.yaw_from_signatures`). The views
are projected into the model's own grid (rows, field of view, columns, ranges) whatever the
LiDAR; what comes from the clouds' sensor (the input sensor) is the intensity's units
(:func:`~mptf_ros.sensors.sensor_config.projection_sensor`). On CUDA the projection runs on the
device too (:mod:`.device`).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.descriptors.base import DescriptorError, squared_l2, stack_pairs
from mptf_ros.sensors.pointcloud import Cloud
from mptf_ros.sensors.sensor_config import SensorConfig, projection_sensor

__all__ = ["MptfDescriptor", "torch_threads"]


class MptfDescriptor:
    """The TorchScript MPTF-Net: RIV + NDT BEV -> 256-d unit descriptor; azimuth yaw signature."""

    name = "mptf"
    #: L2 between unit descriptors (0..2); used unless the model file or config says otherwise
    default_distance_threshold = 0.8

    def __init__(self, model_path: str | Path, sensor: SensorConfig | None = None, device: str = "auto",
                 signature_width: int = 360, cpu_threads: int = 0, device_pipeline: bool | None = None,
                 precision: str = "fp32", input_sensor: SensorConfig | None = None) -> None:
        """``sensor``: refuse a file whose projection grid is not this one (``load_model``).
        ``input_sensor``: the clouds' sensor (:meth:`use_input_sensor`; None until known: the
        model's intensity units). ``device_pipeline``: project on the model's device with torch
        (``model.device``); the default (None) does so on CUDA only, so the CPU keeps the numpy
        views. ``precision`` (fp32 | bf16 | fp16) applies to that pipeline, within
        ``device.PRECISION_TOLERANCE``."""
        import torch

        from mptf_ros.model import load_model

        if cpu_threads > 0:
            torch.set_num_threads(int(cpu_threads))

        path = Path(model_path)
        if not path.is_file():
            raise DescriptorError(f"model file {path} not found (set model_path, or use descriptor scan_context)")
        dev = _pick_device(device)
        try:
            self.model = load_model(path, dev, sensor=sensor)
        except (ValueError, RuntimeError, OSError) as err:
            raise DescriptorError(f"cannot load model {path}: {err}") from err
        #: the clouds' sensor preset (None: not known yet)
        self.input_sensor: SensorConfig | None = None
        #: the grid the views are projected into: the model's, with the input sensor's intensity units
        self.sensor: SensorConfig = self.model.sensor
        self.model_sha256: str = str(self.model.sha256)
        self.device = dev
        self.model_path = path
        self.signature_width = int(signature_width)
        self.dim = int(self.model.descriptor_dim)
        threshold = getattr(self.model, "distance_threshold", None)
        if isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold > 0:
            self.default_distance_threshold = float(threshold)
        self._check_forward(path)
        if input_sensor is not None:
            self.use_input_sensor(input_sensor)
        self._device_path: Any = None
        if device_pipeline if device_pipeline is not None else torch.device(dev).type == "cuda":
            from mptf_ros.descriptors.device import DeviceError, DevicePipeline

            try:
                self._device_path = DevicePipeline(self.model, self.signature_width, precision=precision,
                                                   sensor=self.sensor)
            except DeviceError as err:
                self._leave_device(err)

    @property
    def trained_sensors(self) -> list[dict[str, Any]] | None:
        """The sensors the model file was trained on (``beam_geometry`` records), or None."""
        return self.model.trained_sensors

    def misfit(self, sensor: SensorConfig) -> str | None:
        """None when this model serves clouds of ``sensor``; else the one-line refusal
        (:func:`~mptf_ros.sensors.detect.check_model_fits`)."""
        from mptf_ros.sensors.detect import check_model_fits

        return check_model_fits(self.model.sensor, sensor, self.trained_sensors, self.model_path.name)

    def use_input_sensor(self, sensor: SensorConfig) -> None:
        """The clouds come from ``sensor`` (a preset, detected or configured): refuse it
        (:class:`DescriptorError`, one line) when the model does not serve it, else project its
        clouds into the model's grid with its intensity units from now on."""
        misfit = self.misfit(sensor)
        if misfit:
            raise DescriptorError(misfit)
        self.input_sensor = sensor
        self.sensor = projection_sensor(self.model.sensor, sensor)
        device_path = getattr(self, "_device_path", None)
        if device_path is not None:
            device_path.sensor = self.sensor

    def _check_forward(self, path: Path) -> None:
        """One forward pass on a fixed synthetic input at start: a file whose network gives
        NaN (broken weights) is refused here instead of failing on every cloud."""
        rng = np.random.default_rng(0)
        h, w = self.sensor.height, self.sensor.width
        riv = rng.random((2, h, w), dtype=np.float32)
        bev = rng.random((4, h, w), dtype=np.float32)
        try:
            desc = np.asarray(self.model(riv, bev), dtype=np.float32).reshape(-1)
        except RuntimeError as err:
            raise DescriptorError(f"model {path} fails on a synthetic input: {err}") from err
        if desc.shape != (self.dim,) or not np.isfinite(desc).all():
            raise DescriptorError(f"model {path} gives a non-finite or misshapen descriptor {desc.shape} on a synthetic "
                               "input (broken weights?): refusing it")

    def _leave_device(self, err: Exception) -> None:
        """After a device failure: one log line, then the CPU path (numpy views, CPU model) for
        the rest of the run."""
        from mptf_ros.model import load_model

        logging.getLogger(__name__).error("mptf descriptor on %s: %s; running on the CPU from now on", self.device, err)
        self._device_path = None
        self.model = load_model(self.model_path, "cpu")
        self.device = "cpu"

    def project(self, cloud: Cloud) -> Any:
        if self._device_path is not None:
            from mptf_ros.descriptors.device import DeviceError

            try:
                return self._device_path.project(cloud)
            except DeviceError as err:
                self._leave_device(err)
        from mptf_ros.descriptors.projection import input_views
        from mptf_ros.descriptors.signature import azimuth_signature

        riv, bev = input_views(cloud.xyz, cloud.intensity, self.sensor, bev=self.model.config.bev)
        sig = azimuth_signature(cloud.xyz, self.sensor, width=self.signature_width)
        return riv, bev, sig

    def embed(self, inputs: Any) -> tuple[np.ndarray, np.ndarray]:
        from mptf_ros.descriptors.device import DeviceError, DeviceInputs

        if isinstance(inputs, DeviceInputs):
            if self._device_path is not None:
                try:
                    return self._device_path.embed(inputs)
                except DeviceError as err:
                    self._leave_device(err)
            return self.embed(self.project(inputs.cloud))  # the CPU path, from the cloud
        riv, bev, sig = inputs
        desc = np.asarray(self.model(riv, bev), dtype=np.float32).reshape(-1)
        return desc, sig

    def describe(self, cloud: Cloud) -> tuple[np.ndarray, np.ndarray]:
        return self.embed(self.project(cloud))

    def search_k(self, top_k: int) -> int:
        return int(top_k)

    def describe_many(self, clouds: Iterable[Cloud], batch: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """``(descriptors (N, 256), signatures (N, signature_width))``: the views of each cloud
        as :meth:`project` makes them, the network run on batches of ``batch``."""
        descs: list[np.ndarray] = []
        sigs: list[np.ndarray] = []
        views: list[tuple[np.ndarray, np.ndarray]] = []

        def flush() -> None:
            if views:
                out = np.asarray(self.model(np.stack([r for r, _ in views]), np.stack([b for _, b in views])), np.float32)
                descs.extend(out.reshape(len(views), -1))
                views.clear()

        for cloud in clouds:
            inputs = self.project(cloud)
            if not isinstance(inputs, tuple):  # the device pipeline: one cloud at a time
                flush()
                d, s = self.embed(inputs)
                descs.append(d)
                sigs.append(s)
                continue
            riv, bev, sig = inputs
            views.append((riv, bev))
            sigs.append(sig)
            if len(views) == batch:
                flush()
        flush()
        return stack_pairs(list(zip(descs, sigs)), self.dim)

    def distances(self, query: tuple[np.ndarray, np.ndarray], database: tuple[np.ndarray, np.ndarray],
                  allowed: np.ndarray | None = None, exhaustive: bool = False, fetch: int = 25) -> np.ndarray:
        """``(Q, D)`` L2 distances between the descriptors, as the database's exact search
        gives them (inf where not ``allowed``); ``exhaustive`` changes nothing here."""
        d = np.sqrt(np.maximum(squared_l2(query[0], database[0]), 0.0))
        return d if allowed is None else np.where(allowed, d, np.inf)

    def rerank(self, vector: np.ndarray, signature: np.ndarray, matches: Sequence[Any]) -> list[tuple[Any, float, float]]:
        from mptf_ros.descriptors.signature import yaw_from_signatures

        out = []
        for m in matches:
            yaw = yaw_from_signatures(signature, m.signature) if m.signature is not None and len(m.signature) == len(signature) else math.nan
            out.append((m, float(m.distance), yaw))
        out.sort(key=lambda t: t[1])
        return out


def _pick_device(device: str) -> str:
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def torch_threads(config: Any) -> int:
    """The torch CPU threads of the mptf descriptor: ``cpu_threads``, or for 0 the cores this
    process may use, one fewer when GICP verification runs beside it. Measured on 2 cores at
    10 Hz: torch on both cores with the GICP worker on one of them dropped 2.7 % of the
    clouds; one torch thread dropped none, with the same recall as replay (docs/node.md)."""
    wanted = int(getattr(config, "cpu_threads", 0))
    if wanted > 0:
        return wanted
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    verification = getattr(config, "verification", None)
    return max(1, cores - (1 if verification is not None and verification.icp else 0))
