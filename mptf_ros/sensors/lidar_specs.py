"""Datasheet facts of the spinning LiDARs the sensor presets model, with their sources.

One home for the beam elevations: :class:`~mptf_ros.sensors.sensor_config.SensorConfig` derives a
preset's rows and field of view from them, the synthetic world's
:class:`~mptf_ros.world.LidarModel` fires its beams at them, and
:mod:`mptf_ros.sensors.detect` compares a cloud's elevation histogram with them. Elevations
are in degrees, top beam first. Ouster units are calibrated one by one; their presets take
the span of a published unit of that model (Ouster's own metadata files) with uniform spacing
(the "uniform" beam configuration), so another unit of the model may differ by a few tenths
of a degree. ouster-ros publishes points in the ``os_sensor`` frame, whose origin lies 36 mm
(OS0, OS1) or 74-78 mm (OS2) below the beams' origin (``lidar_to_sensor_transform``): seen from
that origin a return looks higher by about that offset over its range, so the presets' field
of view is raised by the offset seen at 15 m (a typical range), which puts the real OS0-32
frame's returns into their own rows (100 %, 88 % without) and the OS2-128 frame's within one
row of their own (92 %, 31 % without).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["LidarSpec", "LIDAR_SPECS", "uniform_beams", "ROW_REFERENCE_RANGE_M"]

#: Range (m) at which the beam origin's height above the published frame's origin is taken
#: into the presets' field of view.
ROW_REFERENCE_RANGE_M = 15.0


def uniform_beams(top: float, bottom: float, beams: int) -> tuple[float, ...]:
    """``beams`` elevations evenly spaced from ``top`` down to ``bottom`` (degrees)."""
    return tuple(float(v) for v in np.linspace(top, bottom, beams))


def _hdl64e_beams() -> tuple[float, ...]:
    # HDL-64E S2: an upper block of 32 lasers about 1/3 deg apart and a lower block about
    # 1/2 deg apart, +2.0 .. -24.8 deg (26.8 deg vertical FOV; HDL-64E S2 datasheet and user
    # manual 63-HDL64ES2, "Angular resolution"). Also the synthetic KITTI car's sensor.
    return uniform_beams(2.0, -8.33, 32) + uniform_beams(-8.83, -24.8, 32)


@dataclass(frozen=True)
class LidarSpec:
    """One LiDAR model. ``azimuth_steps``: firings per revolution at ``scan_rate_hz`` (the
    datasheet's horizontal resolution); ``intensity_max``: the top of the driver's default
    intensity units; ``layout``: the ROS driver's PointCloud2 layout family (``velodyne``,
    ``ouster``, ``hesai``); ``max_range_m``: the datasheet's range; ``origin_z_m``: height of the
    beams' origin above the origin of the frame the driver publishes points in."""

    name: str
    title: str
    elevations_deg: tuple[float, ...]
    scan_rate_hz: float
    azimuth_steps: int
    max_range_m: float
    intensity_max: float
    layout: str
    source: str
    origin_z_m: float = 0.0

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def top(self) -> float:
        return max(self.elevations_deg)

    @property
    def bottom(self) -> float:
        return min(self.elevations_deg)

    @property
    def row_fov(self) -> tuple[float, float]:
        """(fov_up, fov_down) of a one-row-per-beam range image: the top and bottom beams
        widened by half the mean beam spacing, so evenly spaced beams each lie in the middle
        of their own row (not on a row edge, where a tenth of a degree of calibration moves
        two beams into one row), raised by the beam origin's height seen at
        :data:`ROW_REFERENCE_RANGE_M`."""
        half = (self.top - self.bottom) / (self.beams - 1) / 2.0
        lift = math.degrees(math.atan2(self.origin_z_m, ROW_REFERENCE_RANGE_M))
        return round(self.top + half + lift, 3), round(self.bottom - half + lift, 3)


_VELODYNE = "velodyne"
_OUSTER = "ouster"
_HESAI = "hesai"

# Sources (all public):
_SRC_VLP16 = "Velodyne VLP-16 user manual (63-9243), laser elevation table: -15..+15 deg every 2 deg"
_SRC_VLP32C = ("Velodyne VLP-32C user manual (63-9325), vertical angle table (the same table as the "
               "VLP-32C constants of the ROS/Autoware velodyne drivers)")
_SRC_HDL32E = ("velodyne_pointcloud params/32db.yaml (ros-drivers/velodyne, 'standard Velodyne HDL-32E "
               "calibration'): vert_correction -30.67..+10.67 deg every 4/3 deg")
_SRC_HDL64E = "Velodyne HDL-64E S2 datasheet and user manual: +2.0..-24.8 deg, upper block 1/3 deg, lower 1/2 deg"
_SRC_OUSTER = "Ouster sensor metadata beam_altitude_angles of a published unit ({}), uniform beam spacing"
_SRC_OUSTER_NOMINAL = "Ouster {} datasheet (rev 6), uniform beam spacing, {}"
_SRC_XT32 = "Hesai PandarGeneral SDK pandarXT_elev_angle_map (PandarXT-32): +15..-16 deg every 1 deg"
_SRC_P64 = "Hesai PandarGeneral SDK pandar64_elev_angle_map (Pandar64 default angle correction)"

_VLP32C = (-25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148,
           -5.333, 1.333, 0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667,
           -3.0, 7.0, 4.667, -2.333, -2.0, 15.0, 10.333, -1.333)  # in firing order (laser id)
_PANDAR64 = (14.882, 11.032, 8.059, 5.057, 3.04, 2.028, 1.86, 1.688, 1.522, 1.351, 1.184, 1.013, 0.846,
             0.675, 0.508, 0.337, 0.169, 0.0, -0.169, -0.337, -0.508, -0.675, -0.845, -1.013, -1.184,
             -1.351, -1.522, -1.688, -1.86, -2.028, -2.198, -2.365, -2.536, -2.7, -2.873, -3.04, -3.21,
             -3.375, -3.548, -3.712, -3.884, -4.05, -4.221, -4.385, -4.558, -4.72, -4.892, -5.057,
             -5.229, -5.391, -5.565, -5.726, -5.898, -6.061, -7.063, -8.059, -9.06, -9.885, -11.032,
             -12.006, -12.974, -13.93, -18.889, -24.897)


def _ouster(name: str, title: str, top: float, bottom: float, beams: int, max_range: float, source: str) -> LidarSpec:
    # ouster-ros publishes 1024 columns at 10 Hz by default (lidar_mode 1024x10); the default
    # `intensity` field is the signal (photon counts, no fixed maximum), `reflectivity` the
    # calibrated 8-bit reflectivity: intensity_max 255 is that of reflectivity. The beams'
    # origin sits above os_sensor's by lidar_to_sensor_transform's z: 36.18 mm on OS0 and OS1,
    # 78.296 mm on the OS2-128 unit (74.296 on the OS2-32 one; metadata files above).
    origin_z = 0.078296 if name.startswith("os2_1") else 0.074296 if name.startswith("os2") else 0.03618
    return LidarSpec(name, title, uniform_beams(top, bottom, beams), 10.0, 1024, max_range, 255.0, _OUSTER, source,
                     origin_z)


LIDAR_SPECS: dict[str, LidarSpec] = {
    s.name: s
    for s in (
        LidarSpec("vlp16", "Velodyne VLP-16 (Puck)", uniform_beams(15.0, -15.0, 16), 10.0, 1800, 100.0, 255.0,
                  _VELODYNE, _SRC_VLP16),
        LidarSpec("vlp32c", "Velodyne VLP-32C (Ultra Puck)", tuple(sorted(_VLP32C, reverse=True)), 10.0, 1800, 200.0,
                  255.0, _VELODYNE, _SRC_VLP32C),
        LidarSpec("hdl32e", "Velodyne HDL-32E", uniform_beams(10.67, -30.67, 32), 10.0, 2170, 100.0, 255.0,
                  _VELODYNE, _SRC_HDL32E),
        LidarSpec("hdl64e", "Velodyne HDL-64E S2", _hdl64e_beams(), 10.0, 2000, 120.0, 255.0, _VELODYNE, _SRC_HDL64E),
        _ouster("os0_32", "Ouster OS0-32", 43.88, -45.4, 32, 50.0,
                _SRC_OUSTER.format("ouster-sdk tests/pcaps/OS-0-32-U1_v2.2.0_1024x10.json")),
        _ouster("os0_64", "Ouster OS0-64", 45.85, -45.46, 64, 50.0,
                _SRC_OUSTER.format("ouster-sdk ouster_ros/metadata/os0_64.json, OS-0-64-U13")),
        _ouster("os0_128", "Ouster OS0-128", 45.75, -46.26, 128, 50.0,
                _SRC_OUSTER.format("ouster-sdk tests/pcaps/OS-0-128-U1_v2.3.0_1024x10.json")),
        _ouster("os1_32", "Ouster OS1-32", 21.2, -21.2, 32, 120.0,
                _SRC_OUSTER_NOMINAL.format("OS1", "42.4 deg vertical FOV (+21.2..-21.2)")),
        _ouster("os1_64", "Ouster OS1-64", 21.02, -21.41, 64, 120.0,
                _SRC_OUSTER.format("ouster-sdk ouster_ros/metadata/os1_64.json, OS-1-64-U02")),
        _ouster("os1_128", "Ouster OS1-128", 20.95, -21.82, 128, 120.0,
                _SRC_OUSTER.format("ouster-sdk tests/pcaps/OS-1-128_v2.3.0_1024x10.json")),
        _ouster("os2_32", "Ouster OS2-32", 10.87, -10.48, 32, 240.0,
                _SRC_OUSTER.format("ouster-sdk tests/pcaps/OS-2-32-U0_v2.0.0_1024x10.json")),
        _ouster("os2_64", "Ouster OS2-64", 11.25, -11.25, 64, 240.0,
                _SRC_OUSTER_NOMINAL.format("OS2", "22.5 deg vertical FOV (+11.25..-11.25)")),
        _ouster("os2_128", "Ouster OS2-128", 10.76, -11.09, 128, 240.0,
                _SRC_OUSTER.format("ouster-sdk tests/pcaps/OS-2-128-U1_v2.3.0_1024x10.json")),
        LidarSpec("pandar_xt32", "Hesai PandarXT-32", uniform_beams(15.0, -16.0, 32), 10.0, 2000, 120.0, 255.0,
                  _HESAI, _SRC_XT32),
        LidarSpec("pandar64", "Hesai Pandar64", _PANDAR64, 10.0, 1800, 200.0, 255.0, _HESAI, _SRC_P64),
    )
}
