"""Place descriptors: a cloud in, a database vector and a yaw signature out.

- :mod:`.base`: the :class:`Descriptor` interface every implementation follows;
- :mod:`.mptf`: the TorchScript MPTF-Net (:class:`MptfDescriptor`), with the network's input
  views in :mod:`.projection` (numpy) and :mod:`.projection_torch` / :mod:`.device` (torch,
  CUDA);
- :mod:`.scan_context`: Scan Context (:class:`ScanContextDescriptor`), training free;
- :mod:`.signature`: the azimuth signatures the yaw between two scans comes from;
- :mod:`.pictures`: what the network sees, as images (``mptf show``).

:func:`make_descriptor` builds the one named by the ``descriptor`` setting.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mptf_ros.descriptors.base import Descriptor, DescriptorError
from mptf_ros.descriptors.mptf import MptfDescriptor, torch_threads
from mptf_ros.descriptors.scan_context import ScanContextDescriptor
from mptf_ros.model.export import ModelFileError
from mptf_ros.model.shipped import shipped_model_for
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = ["Descriptor", "DescriptorError", "MptfDescriptor", "ScanContextDescriptor", "make_descriptor", "needs_sensor", "check_model_file"]


def make_descriptor(config: Any) -> Descriptor:
    """The descriptor named by ``config.descriptor`` (a ``RecognizerConfig`` or any object with
    ``descriptor``, ``sensor``, ``model_path``, ``device``). Raises :class:`DescriptorError` with
    one clear line when it cannot be built.

    ``mptf``: ``model_path`` empty = the shipped model that serves ``sensor`` (the default one
    for ``auto``); the views are projected into the model's own grid with the sensor's
    intensity units, and a ``sensor`` the model does not serve (outside the envelope of the
    sensors it was trained on: ``sensors.detect.check_model_fits``) is refused. With ``auto``
    the sensor is told later (:meth:`MptfDescriptor.use_input_sensor`, once
    :func:`~mptf_ros.sensors.resolve.resolve_sensor` has seen the clouds). ``scan_context``: the
    preset's range limits (``auto``: the nuScenes preset's). ``sensor`` may also be a
    ``SensorConfig``.
    """
    name = config.descriptor
    wanted = None if config.sensor == "auto" else (
        SensorConfig.preset(config.sensor) if isinstance(config.sensor, str) else config.sensor)
    if name == "scan_context":
        return ScanContextDescriptor(wanted or SensorConfig.nuscenes())
    if name == "mptf":
        try:
            path = Path(config.model_path) if config.model_path else shipped_model_for(wanted)
        except ModelFileError as err:
            raise DescriptorError(str(err)) from err
        if not path.is_file():
            raise DescriptorError(f"model file {path} not found (set model_path, or use descriptor scan_context)")
        descriptor = MptfDescriptor(path, sensor=None, device=getattr(config, "device", "auto"),
                                    cpu_threads=torch_threads(config))
        if wanted is not None:
            descriptor.use_input_sensor(wanted)
        return descriptor
    raise DescriptorError(f"unknown descriptor {name!r}; choose mptf or scan_context")


def needs_sensor(config: Any) -> bool:
    """Whether :func:`make_descriptor` must know the sensor first: ``sensor: auto`` with the
    ``mptf`` descriptor and no ``model_path``, when more than one shipped model could serve.
    A node then builds once the first clouds have told the sensor, as replay always does."""
    from mptf_ros.model.shipped import shipped_models

    return (config.descriptor == "mptf" and not config.model_path and config.sensor == "auto"
            and len(shipped_models()) > 1)


def check_model_file(config: Any) -> None:
    """Refuse at once (one line) a ``model_path`` that is not a file, before anything reads a
    cloud: replay and slam call it before they look for the sensor."""
    if config.descriptor == "mptf" and config.model_path and not Path(config.model_path).is_file():
        raise DescriptorError(f"model file {config.model_path} not found (set model_path, or use descriptor scan_context)")
