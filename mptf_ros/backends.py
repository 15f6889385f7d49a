"""Descriptor back ends: a cloud in, a database vector and a compact yaw signature out.

Two back ends share one small interface, so the recognizer, the evaluation and the
benchmarks never care which one runs:

- ``project(cloud)`` builds the back end's inputs (the two MPTF views, or the Scan Context
  grid); ``embed(inputs)`` turns them into ``(descriptor float32 (dim,), signature uint8 (n,))``;
  ``describe(cloud)`` is both.
- ``rerank(descriptor, signature, matches)`` scores the database matches exactly and gives each
  a yaw: ``[(match, distance, yaw)]`` best first.
- ``describe_many(clouds)`` and ``distances(query, database, allowed)``: the same
  descriptors and the same ranking for a whole evaluation split (``mptf evaluate``), so what is
  measured is what the node runs; ``exhaustive=True`` is Scan Context's paper protocol (every
  database entry compared exactly, no ring-key prefilter).

``mptf``: the TorchScript MPTF-Net (CUDA when present, else CPU); distance = the L2 distance
between unit descriptors found by FAISS; yaw from the azimuth signatures
(``verification.yaw_from_signatures``). ``scan_context``: the ring key is searched in FAISS,
then the exact column-shift Scan Context distance on the stored (quantised) descriptor ranks
the candidates and gives the yaw.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mptf_ros import scan_context as sc
from mptf_ros.pointcloud import Cloud
from mptf_ros.projection import SensorConfig

__all__ = ["Backend", "MptfBackend", "ScanContextBackend", "make_backend", "resolve_sensor", "backend_differs",
           "BackendError"]


class BackendError(ValueError):
    """A back end cannot be built (missing or broken model file, unknown name)."""


class Backend(Protocol):
    name: str
    dim: int
    default_distance_threshold: float
    model_sha256: str
    sensor: SensorConfig

    def project(self, cloud: Cloud) -> Any: ...

    def embed(self, inputs: Any) -> tuple[np.ndarray, np.ndarray]: ...

    def describe(self, cloud: Cloud) -> tuple[np.ndarray, np.ndarray]: ...

    def search_k(self, top_k: int) -> int: ...

    def rerank(self, descriptor: np.ndarray, signature: np.ndarray, matches: Sequence[Any]) -> list[tuple[Any, float, float]]: ...

    def describe_many(self, clouds: Iterable[Cloud]) -> tuple[np.ndarray, np.ndarray]: ...

    def distances(self, query: tuple[np.ndarray, np.ndarray], database: tuple[np.ndarray, np.ndarray],
                  allowed: np.ndarray | None = None, exhaustive: bool = False, fetch: int = 25) -> np.ndarray: ...


def _stack(pairs: list[tuple[np.ndarray, np.ndarray]], dim: int) -> tuple[np.ndarray, np.ndarray]:
    if not pairs:
        return np.zeros((0, dim), np.float32), np.zeros((0, 0), np.uint8)
    return np.stack([d for d, _ in pairs]).astype(np.float32), np.stack([s for _, s in pairs])


class ScanContextBackend:
    """Scan Context (20 rings x 60 sectors, 80 m): ring key in FAISS, exact shift distance after."""

    name = "scan_context"
    model_sha256 = ""
    #: the reference implementation's threshold range is 0.1-0.3; 0.2 as SC-LeGO-LOAM
    default_distance_threshold = 0.2

    def __init__(
        self,
        sensor: SensorConfig | None = None,
        config: sc.ScanContextConfig | None = None,
        num_candidates: int = 10,
    ) -> None:
        self.sensor = sensor or SensorConfig.nuscenes()
        self.config = config or sc.ScanContextConfig(max_range=self.sensor.max_range)
        if num_candidates < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
        self.num_candidates = int(num_candidates)
        self.dim = self.config.num_rings

    def project(self, cloud: Cloud) -> np.ndarray:
        return sc.scan_context(cloud.xyz, self.config)

    def embed(self, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The quantised grid is what the database keeps; the ring key comes from the same
        # quantised values so a stored and a fresh descriptor agree exactly.
        signature = sc.quantize(inputs, self.config)
        grid = sc.dequantize(signature, self.config)
        return sc.ring_key(grid).astype(np.float32), signature

    def describe(self, cloud: Cloud) -> tuple[np.ndarray, np.ndarray]:
        return self.embed(self.project(cloud))

    def search_k(self, top_k: int) -> int:
        """Ring-key neighbours fetched from FAISS before the exact comparison."""
        return max(int(top_k), self.num_candidates)

    def describe_many(self, clouds: Iterable[Cloud]) -> tuple[np.ndarray, np.ndarray]:
        """``(ring keys (N, rings), quantised grids (N, rings * sectors))`` of many clouds."""
        return _stack([self.describe(c) for c in clouds], self.dim)

    def distances(self, query: tuple[np.ndarray, np.ndarray], database: tuple[np.ndarray, np.ndarray],
                  allowed: np.ndarray | None = None, exhaustive: bool = False, fetch: int = 25) -> np.ndarray:
        """``(Q, D)`` Scan Context distances as the node ranks them: the ``search_k(fetch)``
        nearest ring keys among the ``allowed`` entries, then the exact best-shift distance on
        the stored grids; the others inf. ``exhaustive``: the exact distance against every
        allowed entry (the paper's protocol)."""
        q_grid = np.stack([sc.dequantize(s, self.config) for s in query[1]])
        db_grid = np.stack([sc.dequantize(s, self.config) for s in database[1]])
        ok = np.ones((len(q_grid), len(db_grid)), dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)
        if exhaustive:
            d, _ = sc.sc_distance_matrix(q_grid, db_grid)
            return np.where(ok, d, np.inf)
        keys = np.sqrt(np.maximum(_sq_l2(query[0], database[0]), 0.0))
        keys[~ok] = np.inf
        n = min(self.search_k(fetch), len(db_grid))
        out = np.full(keys.shape, np.inf)
        for i in range(len(q_grid)):
            cand = np.argpartition(keys[i], n - 1)[:n] if n < len(db_grid) else np.arange(len(db_grid))
            cand = cand[np.isfinite(keys[i, cand])]
            if len(cand):
                out[i, cand] = sc.sc_distance_matrix(q_grid[i:i + 1], db_grid[cand])[0][0]
        return out

    def rerank(self, descriptor: np.ndarray, signature: np.ndarray, matches: Sequence[Any]) -> list[tuple[Any, float, float]]:
        query = sc.dequantize(signature, self.config)
        usable = [m for m in matches if m.signature is not None]
        if not usable:
            return []
        grids = np.stack([sc.dequantize(m.signature, self.config) for m in usable])
        d, best = sc.sc_distance_matrix(query[None], grids)  # one vectorised pass
        out = [(m, float(d[0, i]), sc.shift_to_yaw(int(best[0, i]), self.config.num_sectors)) for i, m in enumerate(usable)]
        out.sort(key=lambda t: t[1])
        return out


class MptfBackend:
    """The TorchScript MPTF-Net: RIV + NDT BEV -> 256-d unit descriptor; azimuth yaw signature."""

    name = "mptf"
    #: L2 between unit descriptors (0..2); used unless the model file or config says otherwise
    default_distance_threshold = 0.8

    def __init__(self, model_path: str | Path, sensor: SensorConfig | None = None, device: str = "auto",
                 signature_width: int = 360, cpu_threads: int = 0, device_pipeline: bool | None = None,
                 precision: str = "fp32") -> None:
        """``device_pipeline``: project on the model's device with torch (``model.device``); the
        default (None) does so on CUDA only, so the CPU keeps the numpy views. ``precision``
        (fp32 | bf16 | fp16) applies to that pipeline, within ``device.PRECISION_TOLERANCE``."""
        import torch

        from mptf_ros.model import load_model

        if cpu_threads > 0:
            torch.set_num_threads(int(cpu_threads))

        path = Path(model_path)
        if not path.is_file():
            raise BackendError(f"model file {path} not found (set model_path, or use descriptor scan_context)")
        dev = _pick_device(device)
        try:
            self.model = load_model(path, dev, sensor=sensor)
        except (ValueError, RuntimeError, OSError) as err:
            raise BackendError(f"cannot load model {path}: {err}") from err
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
        self._device_path: Any = None
        if device_pipeline if device_pipeline is not None else torch.device(dev).type == "cuda":
            from mptf_ros.model.device import DeviceError, DevicePipeline

            try:
                self._device_path = DevicePipeline(self.model, self.signature_width, precision=precision)
            except DeviceError as err:
                self._leave_device(err)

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
            raise BackendError(f"model {path} fails on a synthetic input: {err}") from err
        if desc.shape != (self.dim,) or not np.isfinite(desc).all():
            raise BackendError(f"model {path} gives a non-finite or misshapen descriptor {desc.shape} on a synthetic "
                               "input (broken weights?): refusing it")

    def _leave_device(self, err: Exception) -> None:
        """After a device failure: one log line, then the CPU path (numpy views, CPU model) for
        the rest of the run."""
        from mptf_ros.model import load_model

        logging.getLogger(__name__).error("mptf back end on %s: %s; running on the CPU from now on", self.device, err)
        self._device_path = None
        self.model = load_model(self.model_path, "cpu", sensor=self.sensor)
        self.device = "cpu"

    def project(self, cloud: Cloud) -> Any:
        if self._device_path is not None:
            from mptf_ros.model.device import DeviceError

            try:
                return self._device_path.project(cloud)
            except DeviceError as err:
                self._leave_device(err)
        from mptf_ros.projection import azimuth_signature, input_views

        riv, bev = input_views(cloud.xyz, cloud.intensity, self.sensor, bev=self.model.config.bev)
        sig = azimuth_signature(cloud.xyz, self.sensor, width=self.signature_width)
        return riv, bev, sig

    def embed(self, inputs: Any) -> tuple[np.ndarray, np.ndarray]:
        from mptf_ros.model.device import DeviceError, DeviceInputs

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
        return _stack(list(zip(descs, sigs)), self.dim)

    def distances(self, query: tuple[np.ndarray, np.ndarray], database: tuple[np.ndarray, np.ndarray],
                  allowed: np.ndarray | None = None, exhaustive: bool = False, fetch: int = 25) -> np.ndarray:
        """``(Q, D)`` L2 distances between the descriptors, as the database's exact search
        gives them (inf where not ``allowed``); ``exhaustive`` changes nothing here."""
        d = np.sqrt(np.maximum(_sq_l2(query[0], database[0]), 0.0))
        return d if allowed is None else np.where(allowed, d, np.inf)

    def rerank(self, descriptor: np.ndarray, signature: np.ndarray, matches: Sequence[Any]) -> list[tuple[Any, float, float]]:
        from mptf_ros.verification import yaw_from_signatures

        out = []
        for m in matches:
            yaw = yaw_from_signatures(signature, m.signature) if m.signature is not None and len(m.signature) == len(signature) else math.nan
            out.append((m, float(m.distance), yaw))
        out.sort(key=lambda t: t[1])
        return out


def _sq_l2(q: np.ndarray, db: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    db = np.asarray(db, dtype=np.float64)
    return (q * q).sum(1)[:, None] + (db * db).sum(1)[None, :] - 2.0 * q @ db.T


def _pick_device(device: str) -> str:
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def torch_threads(config: Any) -> int:
    """The torch CPU threads of the mptf back end: ``cpu_threads``, or for 0 the cores this
    process may use, one fewer when GICP verification runs beside it. Measured on 2 cores at
    10 Hz: torch on both cores with the GICP worker on one of them dropped 2.7 % of the
    clouds; one torch thread dropped none, with the same recall as replay (README)."""
    wanted = int(getattr(config, "cpu_threads", 0))
    if wanted > 0:
        return wanted
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    verification = getattr(config, "verification", None)
    return max(1, cores - (1 if verification is not None and verification.icp else 0))


def make_backend(config: Any) -> Backend:
    """The back end named by ``config.descriptor`` (a ``RecognizerConfig`` or any object with
    ``descriptor``, ``sensor``, ``model_path``, ``device``). Raises :class:`BackendError` with
    one clear line when it cannot be built.

    ``mptf``: ``model_path`` empty = the shipped model that fits ``sensor`` (the default one
    for ``auto``); the projections use the model's own geometry, and a ``sensor`` preset
    whose geometry does not fit it (rows, field of view: ``sensor_detect.check_model_fits``)
    is refused. ``scan_context``: the preset's range limits (``auto``: the nuScenes preset's,
    until :func:`resolve_sensor` has seen the clouds).
    """
    name = config.descriptor
    wanted = None if config.sensor == "auto" else (
        SensorConfig.preset(config.sensor) if isinstance(config.sensor, str) else config.sensor)
    if name == "scan_context":
        return ScanContextBackend(wanted or SensorConfig.nuscenes())
    if name == "mptf":
        path = Path(config.model_path) if config.model_path else _shipped_model_for(wanted)
        if not path.is_file():
            raise BackendError(f"model file {path} not found (set model_path, or use descriptor scan_context)")
        backend = MptfBackend(path, sensor=None, device=getattr(config, "device", "auto"),
                              cpu_threads=torch_threads(config))
        if wanted is not None:
            from mptf_ros.sensor_detect import check_model_fits

            misfit = check_model_fits(backend.sensor, wanted)
            if misfit:
                raise BackendError(f"model {path} does not fit sensor {wanted.name}: {misfit}")
        return backend
    raise BackendError(f"unknown descriptor {name!r}; choose mptf or scan_context")


def _shipped_model_for(sensor: SensorConfig | None) -> Path:
    """The shipped model whose geometry fits ``sensor`` (the default model when ``None``)."""
    from mptf_ros.config import shipped_model_candidates, shipped_model_path, shipped_models
    from mptf_ros.model.export import ModelFileError, read_model_sensor
    from mptf_ros.sensor_detect import check_model_fits

    models = shipped_models()
    if not models:
        looked = ", ".join(str(p) for p in shipped_model_candidates())
        raise BackendError(f"the shipped model {shipped_model_path().name} is not installed (looked in {looked}); "
                           "set model_path to a TorchScript model or use descriptor scan_context")
    if sensor is None:
        return models[0]
    fitting = []
    for path in models:
        try:
            if check_model_fits(read_model_sensor(path), sensor) is None:
                fitting.append(path)
        except ModelFileError:
            continue
    if not fitting:
        names = ", ".join(f"{p.name} ({read_model_sensor(p).name})" for p in models)
        raise BackendError(f"no shipped model fits sensor {sensor.name} (shipped: {names}): train one (mptf train) and "
                           "set model_path, or use descriptor scan_context")
    return fitting[0]


def backend_differs(backend: Backend, config: Any) -> bool:
    """Whether ``make_backend(config)`` would build something else than ``backend`` (another
    model file, other range limits): after :func:`resolve_sensor`, a rebuild is needed only then."""
    if backend.name != config.descriptor:
        return True
    wanted = None if config.sensor == "auto" else SensorConfig.preset(config.sensor)
    if isinstance(backend, MptfBackend):
        path = Path(config.model_path) if config.model_path else _shipped_model_for(wanted)
        return path.resolve() != backend.model_path.resolve()
    ranges = (wanted or SensorConfig.nuscenes()).min_range, (wanted or SensorConfig.nuscenes()).max_range
    return ranges != (backend.sensor.min_range, backend.sensor.max_range)


def resolve_sensor(config: Any, msgs: Sequence[Any]) -> tuple[Any, str]:
    """The config to run on a stream whose first PointCloud2 messages are ``msgs``, and one
    line saying what was detected and chosen.

    ``sensor: auto`` becomes the detected preset (``sensor_detect``; with ``scan_context`` the
    nuScenes preset's ranges when nothing fits). An explicit preset is checked against the
    clouds: clouds that do not fit it are refused, so a mismatched projection never runs
    silently. Raises :class:`BackendError` with one line.
    """
    from mptf_ros.sensor_detect import check_model_fits, detect_from_msgs

    if config.descriptor == "mptf" and config.model_path and not Path(config.model_path).is_file():
        raise BackendError(f"model file {config.model_path} not found (set model_path, or use descriptor scan_context)")
    try:
        found = detect_from_msgs(list(msgs), config.intensity_field or None)
    except ValueError as err:
        found, note = None, f"the sensor could not be told from the first clouds ({err})"
    else:
        note = f"sensor detected: {found.reason}"
    if config.sensor == "auto":
        if found is not None:
            return config.replace(sensor=found.preset), note
        if config.descriptor == "scan_context":
            return config.replace(sensor="nuscenes"), f"{note}; Scan Context with the nuscenes preset's ranges"
        raise BackendError(f"sensor: auto: {note}")
    if found is not None and config.descriptor == "mptf":
        misfit = check_model_fits(SensorConfig.preset(config.sensor), found.sensor)
        if misfit:
            raise BackendError(f"the clouds do not fit sensor {config.sensor} ({found.reason}): {misfit}")
    return config, note
