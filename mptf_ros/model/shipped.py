"""The models shipped with the package, and which one serves a sensor.

Shipped models live in the checkout's ``models/`` (a ``pip install -e``), in
``share/mptf_ros/models`` of a colcon install, or in ``sys.prefix/share/mptf_ros/models`` (a
plain pip install with data files). :func:`shipped_model_for` picks the file that serves a
sensor (``model_path`` empty): the shipped file records the sensors it was trained on,
and serves every sensor within their envelope (``sensors.detect.check_model_fits``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from mptf_ros.model.export import ModelFileError, read_model_sensor, read_trained_sensors
from mptf_ros.sensors.detect import REFUSAL_ADVICE
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = ["SHIPPED_MODEL_NAME", "shipped_model_for", "model_misfit", "shipped_model_path", "shipped_model_candidates", "shipped_models"]

SHIPPED_MODEL_NAME = "mptf_synthetic.pt"


def _model_folders() -> list[Path]:
    """Where shipped models may live, in lookup order: the checkout's ``models/`` (a ``pip
    install -e``), ``share/mptf_ros/models`` of a colcon install (via ament_index_python when
    available), ``sys.prefix/share/mptf_ros/models`` (a plain pip install with data files)."""
    folders = [Path(__file__).resolve().parents[2] / "models"]
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            folders.append(Path(get_package_share_directory("mptf_ros")) / "models")
        except (PackageNotFoundError, LookupError, OSError, ValueError):
            pass  # not installed by colcon, or AMENT_PREFIX_PATH unset
    except ImportError:
        pass
    folders.append(Path(sys.prefix) / "share" / "mptf_ros" / "models")
    return list(dict.fromkeys(folders))


def shipped_model_candidates() -> list[Path]:
    """Where the default shipped model (:data:`SHIPPED_MODEL_NAME`) may live, in lookup order."""
    return [folder / SHIPPED_MODEL_NAME for folder in _model_folders()]


def shipped_model_path() -> Path:
    """The first existing :func:`shipped_model_candidates` entry; when none exists, the first
    whose folder exists (else the first), so callers can report where it was expected."""
    candidates = shipped_model_candidates()
    for path in candidates:
        if path.is_file():
            return path
    return next((p for p in candidates if p.parent.is_dir()), candidates[0])


def shipped_models() -> list[Path]:
    """Every shipped model file (``*.pt`` of the first models folder that has any), the
    default one first."""
    for folder in _model_folders():
        found = sorted(folder.glob("*.pt"), key=lambda p: (p.name != SHIPPED_MODEL_NAME, p.name))
        if found:
            return found
    return []


def model_misfit(path: Path, sensor: SensorConfig) -> str | None:
    """None when the model file ``path`` serves clouds of ``sensor`` (within the envelope of
    its ``trained_sensors``, or of its own geometry for a file without them); else the one-line
    refusal of :func:`~mptf_ros.sensors.detect.check_model_fits`."""
    from mptf_ros.sensors.detect import check_model_fits

    return check_model_fits(read_model_sensor(path), sensor, read_trained_sensors(path), path.name)


def shipped_model_for(sensor: SensorConfig | None) -> Path:
    """The shipped model that serves ``sensor`` (the default model when ``None``);
    :class:`~mptf_ros.model.export.ModelFileError` with one line when none is installed or fits."""
    models = shipped_models()
    if not models:
        looked = ", ".join(str(p) for p in shipped_model_candidates())
        raise ModelFileError(f"the shipped model {shipped_model_path().name} is not installed (looked in {looked}); "
                           "set model_path to a TorchScript model or use descriptor scan_context")
    if sensor is None:
        return models[0]
    fitting, refusals = [], []
    for path in models:
        try:
            misfit = model_misfit(path, sensor)
        except ModelFileError as err:
            refusals.append(str(err))
            continue
        if misfit is None:
            fitting.append(path)
        else:
            refusals.append(misfit)
    if not fitting:
        if len(refusals) == 1:
            raise ModelFileError(f"no shipped model fits sensor {sensor.name}: {refusals[0]}")
        names = ", ".join(f"{p.name}" for p in models)
        raise ModelFileError(f"no shipped model fits sensor {sensor.name} (shipped: {names}): {REFUSAL_ADVICE}")
    return fitting[0]
