"""The LiDAR side: decoding PointCloud2 and scan files (:mod:`.pointcloud`), the projection
geometry of every preset (:mod:`.sensor_config`) and the datasheets behind it
(:mod:`.lidar_specs`), which preset a stream comes from (:mod:`.detect`) and the sensor a run
uses (:mod:`.resolve`)."""

from mptf_ros.sensors.pointcloud import Cloud, cloud_from_msg, load_scan
from mptf_ros.sensors.resolve import SensorError, resolve_sensor
from mptf_ros.sensors.sensor_config import SENSOR_PRESETS, SensorConfig, read_sensor_yaml

__all__ = ["Cloud", "cloud_from_msg", "load_scan", "SensorConfig", "SENSOR_PRESETS", "read_sensor_yaml", "SensorError",
           "resolve_sensor"]
