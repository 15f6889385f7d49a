"""Contract path of the point-cloud decoder (``mptf_ros.pointcloud``); the code lives in
:mod:`mptf_ros.sensors.pointcloud`."""

from mptf_ros.sensors.pointcloud import POINTFIELD_DTYPES, SCAN_FORMATS, Cloud, cloud_from_msg, load_scan

__all__ = ["Cloud", "cloud_from_msg", "load_scan", "POINTFIELD_DTYPES", "SCAN_FORMATS"]
