"""Model files: training checkpoints and self-describing TorchScript exports.

A TorchScript export carries its ``SensorConfig`` and ``ModelConfig`` as the extra file
``mptf_meta.json`` (``torch.jit.save(..., _extra_files=...)``), so ``torch.jit.load`` alone
runs it and ``load_model`` can refuse a file made for another sensor. The ``SensorConfig`` is
the grid the views are projected into; ``trained_sensors`` (when present) lists the geometry of
every sensor of the training data (``beam_geometry``: name, beams, field of view), the envelope
``sensors.detect.check_model_fits`` serves. A checkpoint keeps that list in its extra values
(``trained_sensors``, JSON), from ``mptf train`` through ``mptf whiten`` to ``mptf export``. Both writers are atomic:
a temporary file in the target folder, then ``os.replace``.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import numbers
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mptf_ros.model.config import ModelConfig
from mptf_ros.model.network import MPTFNet
from mptf_ros.sensors.sensor_config import SensorConfig, beam_geometry

__all__ = [
    "ModelFileError",
    "LoadedModel",
    "export_torchscript",
    "load_model",
    "read_model_sensor",
    "read_trained_sensors",
    "read_validated_sensors",
    "VALIDATED_SUFFIX",
    "checkpoint_trained_sensors",
    "save_checkpoint",
    "load_checkpoint",
    "model_from_checkpoint",
    "network_weights",
    "META_NAME",
    "SENSOR_GEOMETRY_FIELDS",
    "sensor_mismatch",
]

META_NAME = "mptf_meta.json"
MODEL_FORMAT = "mptf_ros.model"
CHECKPOINT_FORMAT = "mptf_ros.checkpoint"
VERSION = 1
#: SensorConfig fields that change the projections; a model is refused when one differs.
SENSOR_GEOMETRY_FIELDS = ("height", "width", "fov_up", "fov_down", "max_range", "min_range", "intensity_max")


class ModelFileError(ValueError):
    """A model or checkpoint file is missing, broken, not ours, or made for another sensor."""


@contextmanager
def _quiet_jit() -> Iterator[None]:
    """TorchScript is deprecated in recent torch, but it is the contract's file format
    and what the node loads; keep its deprecation warnings out of users' logs."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, message=r".*torch\.jit.*")
        yield


def _atomic_write(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _unwrap(model: torch.nn.Module) -> MPTFNet:
    inner = getattr(model, "module", model)  # DistributedDataParallel / DataParallel
    if not isinstance(inner, MPTFNet):
        raise TypeError(f"expected an MPTFNet, got {type(model).__name__}")
    return inner


def sensor_mismatch(expected: SensorConfig, stored: SensorConfig) -> list[str]:
    """Human-readable differences in the projection geometry of two sensors (empty if none)."""
    diffs = []
    for name in SENSOR_GEOMETRY_FIELDS:
        a, b = getattr(expected, name), getattr(stored, name)
        if not math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-9):
            diffs.append(f"{name}: model {b} vs requested {a}")
    return diffs


#: The sensor preset assumed for a model exported without one, by its number of rows.
_PRESET_BY_ROWS = {32: "nuscenes", 64: "kitti"}


def _check_model_sensor(cfg: ModelConfig, sensor: SensorConfig) -> None:
    if (sensor.height, sensor.width) != (cfg.rows, cfg.width):
        raise ValueError(
            f"sensor {sensor.name!r} projects {sensor.height}x{sensor.width} but the model expects "
            f"{cfg.rows}x{cfg.width}"
        )


def _trained_records(trained: Any) -> list[dict[str, Any]]:
    """``trained_sensors`` as plain records: SensorConfigs or records, unique, in order."""
    out: list[dict[str, Any]] = []
    for t in trained:
        rec = beam_geometry(t) if isinstance(t, SensorConfig) else {
            "name": str(t["name"]), "beams": int(t["beams"]), "fov_up": float(t["fov_up"]), "fov_down": float(t["fov_down"])}
        if rec["beams"] < 1 or not rec["fov_up"] > rec["fov_down"]:
            raise ValueError(f"trained sensor {rec} has no beams or an empty field of view")
        if rec not in out:
            out.append(rec)
    return out


def _positive_number(value: Any) -> bool:
    """A match threshold a file may carry: a finite number above 0 (a file's JSON may hold anything)."""
    return isinstance(value, numbers.Real) and math.isfinite(value) and value > 0


def export_torchscript(
    model: torch.nn.Module, path: str | Path, sensor: SensorConfig | None = None, half: bool = False,
    trained_sensors: Any = None, distance_threshold: float | None = None,
) -> Path:
    """Script ``model`` and write it to ``path`` with its configs; fp32 unless ``half`` (fp16
    weights, cast back to fp32 by ``load_model``). ``sensor`` defaults to ``model.sensor``, else
    to the preset with the model's row count (32: nuScenes, 64: KITTI), as the two-argument
    call expects. ``trained_sensors``: the SensorConfigs (or ``beam_geometry`` records) of its
    training data, recorded so the file serves every sensor within their envelope; None
    records nothing (the file serves its own geometry only). ``distance_threshold``: the
    descriptor distance under which a match is accepted with this file (its descriptors'
    scale, chosen on validation drives), the back end's default in place of 0.8; None records
    nothing."""
    if distance_threshold is not None and not _positive_number(distance_threshold):
        raise ValueError(f"distance_threshold must be a positive number, got {distance_threshold}")
    net = _unwrap(model)
    cfg = net.config
    sensor = sensor if sensor is not None else getattr(model, "sensor", None)
    if sensor is None and cfg.width == 1056 and cfg.rows in _PRESET_BY_ROWS:
        sensor = SensorConfig.preset(_PRESET_BY_ROWS[cfg.rows])
    if not isinstance(sensor, SensorConfig):
        raise ValueError(
            f"export_torchscript needs the SensorConfig the model was trained for (sensor=...): "
            f"no preset has {cfg.rows} rows"
        )
    _check_model_sensor(cfg, sensor)
    net = copy.deepcopy(net).cpu().float().eval()
    if half:
        net = net.half()
    with _quiet_jit():
        scripted = torch.jit.script(net)
    meta = {
        "format": MODEL_FORMAT,
        "version": VERSION,
        "dtype": "float16" if half else "float32",
        "model_config": cfg.to_dict(),
        "sensor": sensor.to_dict(),
        "torch": torch.__version__,
    }
    if trained_sensors is not None:
        meta["trained_sensors"] = _trained_records(trained_sensors)
    if distance_threshold is not None:
        meta["distance_threshold"] = float(distance_threshold)
    path = Path(path)
    with _quiet_jit():
        _atomic_write(path, lambda tmp: torch.jit.save(scripted, str(tmp), _extra_files={META_NAME: json.dumps(meta)}))
    return path


class LoadedModel:
    """A model file ready for inference: ``model(riv, bev)`` -> numpy descriptors.

    Accepts numpy arrays or torch tensors, one sample ``(2,H,W)`` / ``(4,H,W)`` (returns
    ``(D,)``) or a batch ``(B,2,H,W)`` / ``(B,4,H,W)`` (returns ``(B, D)``), float32.
    """

    def __init__(
        self, module: torch.jit.ScriptModule, sensor: SensorConfig, config: ModelConfig, sha256: str,
        device: torch.device, path: Path, dtype: str, trained_sensors: list[dict[str, Any]] | None = None,
        distance_threshold: float | None = None,
    ) -> None:
        self.module = module
        #: the match threshold the file was made with (``export_torchscript``), None: the back end's
        self.distance_threshold = distance_threshold
        #: every sensor of the training data (beam_geometry records), None for older files
        self.trained_sensors = trained_sensors
        self.sensor = sensor
        self.config = config
        self.sha256 = sha256
        self.device = device
        self.path = path
        self.file_dtype = dtype

    @property
    def descriptor_dim(self) -> int:
        return self.config.descriptor_dim

    @property
    def azimuth_stride(self) -> int:
        """Columns of input per column of the last level (see ``MPTFNet.azimuth_stride``)."""
        return self.config.azimuth_stride

    def _tensor(self, x: Any, channels: int, name: str) -> tuple[torch.Tensor, bool]:
        t = torch.as_tensor(x)
        single = t.dim() == 3
        if single:
            t = t.unsqueeze(0)
        expected = (channels, self.sensor.height, self.sensor.width)
        if t.dim() != 4 or tuple(t.shape[1:]) != expected:
            raise ValueError(f"{name} must be {expected} or (B, *{expected}), got {tuple(t.shape)}")
        return t.to(device=self.device, dtype=torch.float32), single

    def descriptors(self, riv: Any, bev: Any) -> torch.Tensor:
        """Like ``__call__`` but returns a ``(B, D)`` torch tensor on the model's device."""
        r, _ = self._tensor(riv, self.config.riv_channels, "riv")
        b, _ = self._tensor(bev, self.config.bev_channels, "bev")
        if r.shape[0] != b.shape[0]:
            raise ValueError(f"riv and bev batch sizes differ: {r.shape[0]} vs {b.shape[0]}")
        with torch.inference_mode():
            return self.module(r, b)

    def __call__(self, riv: Any, bev: Any) -> np.ndarray:
        single = torch.as_tensor(riv).dim() == 3
        out = self.descriptors(riv, bev).float().cpu().numpy()
        return out[0] if single else out

    def __repr__(self) -> str:
        return (f"LoadedModel({str(self.path)!r}, sensor={self.sensor.name!r}, device={self.device}, "
                f"sha256={self.sha256[:12]}...)")


def _device(device: str | torch.device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"unknown device {device!r}") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return dev


def _read_meta(path: Path) -> dict[str, Any]:
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            name = next(n for n in archive.namelist() if n.endswith("/extra/" + META_NAME))
            meta = json.loads(archive.read(name))
        if not isinstance(meta, dict):
            raise TypeError(f"metadata is a {type(meta).__name__}")
        return meta
    except (OSError, zipfile.BadZipFile, StopIteration, ValueError, KeyError, TypeError) as err:
        raise ModelFileError(f"{path} is not a readable MPTF model file: {err!r}") from err


def read_model_sensor(path: str | Path) -> SensorConfig:
    """The ``SensorConfig`` a model file was made for (its projection grid), read from its
    metadata without torch (a TorchScript file is a zip archive with
    ``<name>/extra/mptf_meta.json``)."""
    path = Path(path)
    meta = _read_meta(path)
    try:
        return SensorConfig.from_dict(meta["sensor"])
    except (ValueError, KeyError, TypeError) as err:
        raise ModelFileError(f"{path} is not a readable MPTF model file: {err!r}") from err


#: The sidecar of a model file trained on one geometry that lists the presets it was validated
#: on beside it (``<model>.validated.json``: ``{"model_sha256": ..., "sensors": [preset names]}``):
#: it serves their envelope as a file with ``trained_sensors`` does, and only while the file
#: has that sha256 (a file trained again in its place does not inherit it).
VALIDATED_SUFFIX = ".validated.json"


def read_validated_sensors(path: str | Path, sha256: str | None = None) -> list[dict[str, Any]] | None:
    """The presets the sidecar of model file ``path`` lists (``beam_geometry`` records); None
    without a sidecar or when it names another file's sha256."""
    path = Path(path)
    side = path.with_name(path.name + VALIDATED_SUFFIX)
    if not side.is_file():
        return None
    try:
        data = json.loads(side.read_text())
        wanted, names = str(data["model_sha256"]), [str(n) for n in data["sensors"]]
        records = _trained_records([SensorConfig.preset(n) for n in names])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ModelFileError(f"{side} is not a list of validated sensors: {err}") from err
    if sha256 is None:
        sha256 = hashlib.sha256(path.read_bytes()).hexdigest()
    return records if sha256 == wanted else None


def _meta_trained_records(path: Path, meta: dict[str, Any]) -> list[dict[str, Any]] | None:
    """The ``trained_sensors`` a model file's metadata records; None when absent."""
    if meta.get("trained_sensors") is None:
        return None
    try:
        return _trained_records(meta["trained_sensors"])
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{path} has broken MPTF metadata: trained_sensors: {err!r}") from err


def _meta_trained(path: Path, meta: dict[str, Any], sha256: str | None = None) -> list[dict[str, Any]] | None:
    recorded = _meta_trained_records(path, meta)
    return read_validated_sensors(path, sha256) if recorded is None else recorded


def read_trained_sensors(path: str | Path) -> list[dict[str, Any]] | None:
    """The ``trained_sensors`` of a model file (``beam_geometry`` records), without torch, or
    those its :data:`VALIDATED_SUFFIX` sidecar lists; None for a file with neither (it serves
    its own geometry only)."""
    path = Path(path)
    return _meta_trained(path, _read_meta(path))


def recorded_trained_sensors(path: str | Path) -> list[dict[str, Any]] | None:
    """The ``trained_sensors`` that a model file's metadata or a checkpoint's extra values
    record (what its network was trained on); None when absent. Unlike
    :func:`read_trained_sensors`, a model file's validated sidecar does not count: it vouches
    for that file only, not for a network made from its weights."""
    path = Path(path)
    try:
        meta = _read_meta(path)
    except ModelFileError:
        return checkpoint_trained_sensors(load_checkpoint(path)["extra"])
    return _meta_trained_records(path, meta)


def checkpoint_trained_sensors(extra: dict[str, Any]) -> list[dict[str, Any]] | None:
    """The ``trained_sensors`` a checkpoint's extra values carry (None when absent)."""
    raw = extra.get("trained_sensors")
    if raw is None:
        return None
    try:
        return _trained_records(json.loads(raw) if isinstance(raw, str) else raw)
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"broken trained_sensors in the checkpoint: {err!r}") from err


def load_model(
    path: str | Path, device: str | torch.device = "cpu", sensor: SensorConfig | None = None, freeze: bool = True
) -> LoadedModel:
    """Load a file written by ``export_torchscript`` onto ``device``.

    Raises ``ModelFileError`` (a ``ValueError``) when the file is missing, not TorchScript,
    not an MPTF model, broken, or made for a sensor whose projection geometry differs from
    ``sensor``. fp16 files are cast to fp32. ``freeze`` folds BatchNorm into the
    convolutions for speed.
    """
    path = Path(path)
    dev = _device(device)
    if not path.is_file():
        raise ModelFileError(f"model file {path} does not exist")
    data = path.read_bytes()
    sha256 = hashlib.sha256(data).hexdigest()
    extra = {META_NAME: ""}
    try:
        with _quiet_jit():
            module = torch.jit.load(io.BytesIO(data), map_location=dev, _extra_files=extra)
    except Exception as err:  # torch raises RuntimeError and others for non-TorchScript bytes
        raise ModelFileError(f"{path} is not a readable TorchScript model file: {err}") from err
    if not extra[META_NAME]:
        raise ModelFileError(f"{path} is TorchScript but not an MPTF model file (no {META_NAME})")
    try:
        meta = json.loads(extra[META_NAME])
        if meta.get("format") != MODEL_FORMAT:
            raise ValueError(f"format is {meta.get('format')!r}, not {MODEL_FORMAT!r}")
        if int(meta.get("version", -1)) > VERSION:
            raise ValueError(f"file version {meta.get('version')} is newer than this code ({VERSION})")
        config = ModelConfig.from_dict(meta["model_config"])
        stored = SensorConfig.from_dict(meta["sensor"])
        trained = _meta_trained(path, meta, sha256)
        threshold = meta.get("distance_threshold")
        if threshold is not None and not _positive_number(threshold):
            raise ValueError(f"distance_threshold {threshold!r} is not a positive number")
    except (ValueError, KeyError, TypeError) as err:
        raise ModelFileError(f"{path} has broken MPTF metadata: {err}") from err
    if sensor is not None:
        diffs = sensor_mismatch(sensor, stored)
        if diffs:
            raise ModelFileError(
                f"{path} was made for sensor {stored.name!r}, not {sensor.name!r}: " + "; ".join(diffs)
            )
    module = module.float().eval()
    if freeze:
        with _quiet_jit():
            module = torch.jit.freeze(module)
    return LoadedModel(module, stored, config, sha256, dev, path, str(meta.get("dtype", "float32")), trained,
                       None if threshold is None else float(threshold))


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    sensor: SensorConfig,
    optimizer: torch.optim.Optimizer | None = None,
    epoch: int = 0,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a training checkpoint (atomic). ``extra`` must hold plain Python values, tensors
    or numbers only (it is read back with ``torch.load(weights_only=True)``)."""
    net = _unwrap(model)
    _check_model_sensor(net.config, sensor)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": VERSION,
        "model_config": net.config.to_dict(),
        "sensor": sensor.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "epoch": int(epoch),
        "extra": dict(extra or {}),
    }
    path = Path(path)
    _atomic_write(path, lambda tmp: torch.save(payload, tmp))
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint: keys model_config (ModelConfig), sensor (SensorConfig), state_dict,
    optimizer (or None), epoch, extra."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ModelFileError(f"{path} is not a readable checkpoint: {err}") from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ModelFileError(f"{path} is not an MPTF checkpoint")
    try:
        return {
            "model_config": ModelConfig.from_dict(payload["model_config"]),
            "sensor": SensorConfig.from_dict(payload["sensor"]),
            "state_dict": payload["state_dict"],
            "optimizer": payload.get("optimizer"),
            "epoch": int(payload.get("epoch", 0)),
            "extra": payload.get("extra") or {},
        }
    except (KeyError, ValueError, TypeError) as err:
        raise ModelFileError(f"{path} has broken checkpoint metadata: {err}") from err


def model_from_checkpoint(path: str | Path) -> tuple[MPTFNet, SensorConfig]:
    """The network of a checkpoint (eval mode, CPU) and the sensor it was trained for."""
    ckpt = load_checkpoint(path)
    model = MPTFNet(ckpt["model_config"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as err:
        raise ModelFileError(f"{path}: weights do not match its model config: {err}") from err
    return model.eval(), ckpt["sensor"]


def network_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], ModelConfig, SensorConfig]:
    """The trainable network of a model file (``export_torchscript``) or a checkpoint
    (``save_checkpoint``), to start training from: ``(state_dict, config, sensor)``, fp32,
    without the learned whitening (``config.whitening`` False), so it loads into
    ``MPTFNet(config)`` and can be whitened again after training. An exported file's weights
    are its stored ones (fp16 in a ``--half`` file, cast to fp32)."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"weights file {path} does not exist")
    try:
        read_model_sensor(path)
        exported = True
    except ModelFileError:
        exported = False
    if exported:
        loaded = load_model(path, "cpu", freeze=False)
        config, sensor, state = loaded.config, loaded.sensor, loaded.module.state_dict()
    else:
        try:
            ckpt = load_checkpoint(path)
        except ModelFileError as err:
            raise ModelFileError(f"{path} is neither an exported MPTF model file nor an MPTF checkpoint") from err
        config, sensor, state = ckpt["model_config"], ckpt["sensor"], ckpt["state_dict"]
    plain = MPTFNet(replace(config, whitening=False))
    wanted = plain.state_dict()
    # A scripted module's state_dict also lists the non-persistent buffers (the blur kernels,
    # which the network rebuilds) and the whitening; keep exactly what MPTFNet saves.
    missing = sorted(set(wanted) - set(state))
    if missing:
        raise ModelFileError(f"{path}: weights do not match its model config (missing {missing[:3]})")
    out = {k: (state[k].float() if state[k].is_floating_point() else state[k]).clone() for k in wanted}
    try:
        plain.load_state_dict(out)
    except RuntimeError as err:
        raise ModelFileError(f"{path}: weights do not match its model config: {err}") from err
    return out, plain.config, sensor
