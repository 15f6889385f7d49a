"""Contract path of the network's input views and the sensor geometry
(``mptf_ros.projection``); the code lives in :mod:`mptf_ros.descriptors.projection`,
:mod:`mptf_ros.descriptors.signature` and :mod:`mptf_ros.sensors.sensor_config`."""

from mptf_ros.descriptors.projection import (
    EPS_IT,
    EPS_P,
    azimuth_columns,
    bev_cells,
    input_views,
    ndt_bev,
    range_image,
    rotate_z,
    standard_bev,
)
from mptf_ros.descriptors.signature import azimuth_signature
from mptf_ros.sensors.sensor_config import SENSOR_PRESETS, SensorConfig

__all__ = ["SensorConfig", "SENSOR_PRESETS", "azimuth_columns", "range_image", "ndt_bev", "standard_bev", "bev_cells",
           "EPS_P", "EPS_IT", "rotate_z", "input_views", "azimuth_signature"]
