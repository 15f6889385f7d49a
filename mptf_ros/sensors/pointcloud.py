"""Point clouds: decoding ``sensor_msgs/PointCloud2`` (rclpy or rosbags messages) and scan files.

One numpy structured view of ``data``, built from ``fields``, ``point_step`` and
``is_bigendian``, decodes every driver layout (Velodyne, Ouster, Livox, Hesai, RoboSense,
nuScenes, Autoware, PCL): padding inside ``point_step`` and at the end of ``row_step`` is
skipped, organized clouds are flattened, and non-finite points are dropped with one mask.
No ROS import: messages are read through their attributes only.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.poses import stamp_ns

__all__ = ["Cloud", "cloud_from_msg", "kept_field_values", "load_scan", "POINTFIELD_DTYPES", "SCAN_FORMATS", "AUTO_INTENSITY",
           "intensity_field_of"]

log = logging.getLogger(__name__)

#: sensor_msgs/PointField datatype constants -> numpy base types.
POINTFIELD_DTYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

SCAN_FORMATS = ("kitti", "nuscenes", "nclt")

_warned_missing_intensity: set[str] = set()


@dataclass
class Cloud:
    """A decoded scan: ``xyz`` (N, 3) float32 in the sensor frame, ``intensity`` (N,) float32 in
    the sensor's raw units, the stamp in nanoseconds and the frame id."""

    xyz: np.ndarray
    intensity: np.ndarray
    stamp_ns: int = 0
    frame_id: str = ""

    def __post_init__(self) -> None:
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ValueError(f"xyz must be (N, 3), got {self.xyz.shape}")
        if self.intensity.shape != (self.xyz.shape[0],):
            raise ValueError(f"intensity must be ({self.xyz.shape[0]},), got {self.intensity.shape}")

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


#: The ``intensity_field`` that reads ``reflectivity`` where a cloud has that field, else
#: ``intensity`` (:func:`intensity_field_of`): ouster-ros's ``intensity`` is the signal, photon
#: counts that fall with range (0..several thousand), its ``reflectivity`` the calibrated 0..255
#: of every other driver, the units the presets and the networks were made for.
AUTO_INTENSITY = "auto"


def intensity_field_of(field_names: Any, intensity_field: str | None) -> str | None:
    """The field a cloud with fields ``field_names`` is read with for the configured
    ``intensity_field``: itself, or for :data:`AUTO_INTENSITY` ``reflectivity`` when the
    cloud has it and ``intensity`` otherwise. ``None``: geometry only."""
    if intensity_field != AUTO_INTENSITY:
        return intensity_field
    return "reflectivity" if "reflectivity" in field_names else "intensity"


def _fields_by_name(msg: Any) -> dict[str, Any]:
    """The message's PointFields by name; ``ValueError`` for a name defined twice."""
    names_seen = [f.name for f in msg.fields]
    duplicates = sorted({n for n in names_seen if names_seen.count(n) > 1})
    if duplicates:
        raise ValueError(f"PointCloud2 defines field {duplicates[0]!r} more than once (fields: {names_seen})")
    return {f.name: f for f in msg.fields}


def _structured_points(msg: Any, by_name: dict[str, Any], wanted: list[str]) -> np.ndarray:
    """One structured view of the message's points with the fields ``wanted`` (a view of
    ``data`` where rows are not padded, else a copy without the padding); ``ValueError``
    naming the problem for a malformed message."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    order = ">" if bool(msg.is_bigendian) else "<"
    for name, value in (("height", height), ("width", width), ("row_step", row_step)):
        if value < 0:  # rclpy refuses these (unsigned fields); other message objects may not
            raise ValueError(f"PointCloud2 {name} must not be negative, got {value}")
    if point_step <= 0:
        raise ValueError(f"PointCloud2 point_step must be positive, got {point_step}")
    for name in wanted:
        if name not in by_name:
            raise ValueError(f"PointCloud2 has no '{name}' field (fields: {sorted(by_name)})")
    formats, offsets = [], []
    for name in wanted:
        field = by_name[name]
        base = POINTFIELD_DTYPES.get(int(field.datatype))
        if base is None:
            raise ValueError(f"PointCloud2 field '{name}' has unknown datatype {field.datatype}")
        size = np.dtype(base).itemsize * max(int(field.count), 1)
        if int(field.offset) + size > point_step:
            raise ValueError(
                f"PointCloud2 field '{name}' (offset {field.offset}, {size} bytes) does not fit in point_step {point_step}"
            )
        formats.append(order + base)
        offsets.append(int(field.offset))
    if row_step < width * point_step:
        raise ValueError(f"PointCloud2 row_step {row_step} is smaller than width * point_step = {width * point_step}")
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
    data = data.reshape(-1).view(np.uint8)
    if data.size != row_step * height:
        raise ValueError(
            f"PointCloud2 data has {data.size} bytes, expected row_step * height = {row_step} * {height} = {row_step * height}"
        )
    dtype = np.dtype({"names": wanted, "formats": formats, "offsets": offsets, "itemsize": point_step})
    if height == 0 or width == 0:
        return np.zeros(0, dtype=dtype)
    if row_step == width * point_step:
        return data.view(dtype)
    return data.reshape(height, row_step)[:, : width * point_step].copy().view(dtype).reshape(-1)  # padded rows


def cloud_from_msg(msg: Any, intensity_field: str | None = "intensity") -> Cloud:
    """Decode a ``sensor_msgs/msg/PointCloud2`` (rclpy or rosbags) into a :class:`Cloud`.

    ``intensity_field`` names the field read as intensity (Ouster users may pick
    ``reflectivity``; :data:`AUTO_INTENSITY` picks it where the cloud has it); a cloud without
    it gets zeros and one warning; ``None`` is the geometry-only mode (zeros, no warning).
    Raises ``ValueError`` naming the problem for a malformed message.
    """
    by_name = _fields_by_name(msg)
    intensity_field = intensity_field_of(by_name, intensity_field)
    has_intensity = intensity_field is not None and intensity_field in by_name
    points = _structured_points(msg, by_name, ["x", "y", "z"] + ([intensity_field] if has_intensity else []))  # type: ignore[list-item]

    xyz = np.empty((points.shape[0], 3), dtype=np.float32)
    with np.errstate(over="ignore"):  # a float64 value beyond float32 becomes inf and is dropped below
        for k, axis in enumerate(("x", "y", "z")):
            xyz[:, k] = points[axis]
    if has_intensity:
        with np.errstate(over="ignore"):
            intensity = points[intensity_field].astype(np.float32)
    else:
        if intensity_field is not None:
            _warn_missing_intensity(intensity_field, sorted(by_name))
        intensity = np.zeros(points.shape[0], dtype=np.float32)
    finite = np.isfinite(xyz).all(axis=1) & np.isfinite(intensity)
    if not finite.all():
        xyz, intensity = xyz[finite], intensity[finite]
    header = msg.header
    return Cloud(xyz=np.ascontiguousarray(xyz), intensity=intensity, stamp_ns=stamp_ns(header), frame_id=str(header.frame_id))


def kept_field_values(msg: Any, field: str, intensity_field: str | None = "intensity") -> tuple[np.ndarray, np.dtype]:
    """``(values, dtype)`` of the PointCloud2 field ``field`` (a ring or a time, say) for exactly
    the points :func:`cloud_from_msg` keeps with that ``intensity_field``, in its order: the
    same finite mask on x, y, z and the intensity field (as float32). ``values`` keep the
    field's own type. ``ValueError`` naming the problem for a malformed message, as the decoder."""
    by_name = _fields_by_name(msg)
    intensity_field = intensity_field_of(by_name, intensity_field)
    masked = ["x", "y", "z"] + ([intensity_field] if intensity_field and intensity_field in by_name else [])
    points = _structured_points(msg, by_name, masked + ([field] if field not in masked else []))
    finite = np.ones(len(points), dtype=bool)
    with np.errstate(over="ignore"):
        for name in masked:  # as cloud_from_msg: float32 coordinates and intensity
            finite &= np.isfinite(points[name].astype(np.float32))
    return points[field][finite], points.dtype[field]


def _warn_missing_intensity(field: str, available: list[str]) -> None:
    if field not in _warned_missing_intensity:
        _warned_missing_intensity.add(field)
        log.warning("PointCloud2 has no '%s' field (fields: %s): using zero intensity", field, available)


def load_scan(path: str | Path, fmt: str) -> Cloud:
    """Read a scan file: ``kitti`` (float32 x, y, z, reflectance), ``nuscenes`` (float32 x, y, z,
    intensity, ring) or ``nclt`` (uint16 x, y, z as ``value * 0.005 - 100``, uint8 intensity,
    uint8 laser; used as stored). Non-finite points are dropped. The stamp is taken from a
    numeric microsecond file name (nuScenes, NCLT), else 0."""
    path = Path(path)
    raw = path.read_bytes()
    if fmt == "kitti":
        arr = _records(raw, 4, np.float32, path)
        xyz, intensity = arr[:, :3], arr[:, 3]
    elif fmt == "nuscenes":
        arr = _records(raw, 5, np.float32, path)
        xyz, intensity = arr[:, :3], arr[:, 3]
    elif fmt == "nclt":
        rec = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
        if len(raw) % rec.itemsize:
            raise ValueError(f"{path}: {len(raw)} bytes is not a whole number of {rec.itemsize}-byte NCLT points")
        arr = np.frombuffer(raw, dtype=rec)
        xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32) * np.float32(0.005) - np.float32(100.0)
        intensity = arr["i"].astype(np.float32)
    else:
        raise ValueError(f"unknown scan format {fmt!r}; choose one of {SCAN_FORMATS}")
    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    intensity = np.ascontiguousarray(intensity, dtype=np.float32)
    finite = np.isfinite(xyz).all(axis=1) & np.isfinite(intensity)
    if not finite.all():
        xyz, intensity = xyz[finite], intensity[finite]
    return Cloud(xyz=xyz, intensity=intensity, stamp_ns=_stamp_from_name(path), frame_id="lidar")


def _records(raw: bytes, ncols: int, dtype: type, path: Path) -> np.ndarray:
    size = np.dtype(dtype).itemsize * ncols
    if len(raw) % size:
        raise ValueError(f"{path}: {len(raw)} bytes is not a whole number of {size}-byte points")
    return np.frombuffer(raw, dtype=dtype).reshape(-1, ncols)


def _stamp_from_name(path: Path) -> int:
    stem = path.name.split(".")[0]
    digits = stem.rsplit("__", 1)[-1]
    return int(digits) * 1000 if digits.isdigit() and len(digits) >= 13 else 0
