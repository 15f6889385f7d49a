"""Which sensor preset a stream runs with: ``sensor: auto`` detected from the first clouds, an
explicit preset checked against them.

The node and ``mptf replay`` both call :func:`resolve_sensor` on the first PointCloud2
messages before they build the recognizer, so the descriptor is built once, for the sensor
that is really there.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mptf_ros.sensors.detect import detect_from_msgs, geometry_fits
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = ["SensorError", "resolve_sensor"]


class SensorError(ValueError):
    """The clouds do not fit the configured sensor, or no preset fits them (one line)."""


def resolve_sensor(config: Any, msgs: Sequence[Any]) -> tuple[Any, str]:
    """The config to run on a stream whose first PointCloud2 messages are ``msgs``, and one
    line saying what was detected and chosen.

    ``sensor: auto`` becomes the detected preset (:mod:`.detect`; with ``scan_context`` the
    nuScenes preset's ranges when nothing fits). An explicit preset is checked against the
    clouds: clouds that do not fit it are refused, so a mismatched projection never runs
    silently. Raises :class:`SensorError` with one line.
    """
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
        raise SensorError(f"sensor: auto: {note}")
    if found is not None and config.descriptor == "mptf":
        want = SensorConfig.preset(config.sensor)
        if not geometry_fits(want, found.sensor):
            got = found.sensor
            raise SensorError(f"the clouds do not fit sensor {config.sensor} ({want.height} rows, {want.fov_up:+g}.."
                              f"{want.fov_down:+g} deg): {found.reason} ({got.height} rows, {got.fov_up:+g}.."
                              f"{got.fov_down:+g} deg); set sensor to {found.preset} or auto")
    return config, note
