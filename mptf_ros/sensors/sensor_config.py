"""The projection geometry of a LiDAR: :class:`SensorConfig` (rows, columns, field of view,
range limits) and its presets, for the datasets and for the LiDARs robots carry."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

__all__ = ["SensorConfig", "SENSOR_PRESETS", "read_sensor_yaml", "projection_sensor", "beam_geometry"]


@dataclass(frozen=True)
class SensorConfig:
    """LiDAR geometry that defines the projections. Angles in signed degrees, ranges in metres.

    ``height`` rows and ``width`` columns are used by both views: the range image has one row
    per beam band between ``fov_up`` and ``fov_down``; the BEV has ``height`` range rings of
    ``max_range / height`` metres.
    """

    name: str = "custom"
    height: int = 32
    width: int = 1056
    fov_up: float = 10.67
    fov_down: float = -30.67
    max_range: float = 80.0
    min_range: float = 1.0
    intensity_max: float = 255.0
    scan_rate_hz: float = 20.0

    def __post_init__(self) -> None:
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"height and width must be positive, got {self.height}x{self.width}")
        if not self.fov_up > self.fov_down:
            raise ValueError(f"fov_up ({self.fov_up}) must be above fov_down ({self.fov_down})")
        if not 0.0 <= self.min_range < self.max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        if self.intensity_max <= 0:
            raise ValueError(f"intensity_max must be positive, got {self.intensity_max}")

    @classmethod
    def nuscenes(cls) -> SensorConfig:
        """Velodyne HDL-32E as in nuScenes (LIDAR_TOP), 20 Hz."""
        return cls(name="nuscenes", height=32, fov_up=10.67, fov_down=-30.67, intensity_max=255.0, scan_rate_hz=20.0)

    @classmethod
    def kitti(cls) -> SensorConfig:
        """Velodyne HDL-64E as in KITTI odometry (the OverlapTransformer field of view), 10 Hz."""
        return cls(name="kitti", height=64, fov_up=3.0, fov_down=-25.0, intensity_max=1.0, scan_rate_hz=10.0)

    @classmethod
    def nclt(cls) -> SensorConfig:
        """Velodyne HDL-32E as in NCLT (stored with the ground below), 10 Hz."""
        return cls(name="nclt", height=32, fov_up=4.0, fov_down=-35.0, intensity_max=255.0, scan_rate_hz=10.0)

    # -- presets of the LiDARs robots carry (mptf_ros.sensors.lidar_specs: beams, sources) -----------
    @classmethod
    def vlp16(cls) -> SensorConfig:
        """Velodyne VLP-16: 16 beams +15..-15 deg, 10 Hz, intensity 0..255."""
        return cls.from_spec("vlp16")

    @classmethod
    def vlp32c(cls) -> SensorConfig:
        """Velodyne VLP-32C: 32 beams +15..-25 deg (dense near the horizon), 10 Hz."""
        return cls.from_spec("vlp32c")

    @classmethod
    def hdl32e(cls) -> SensorConfig:
        """Velodyne HDL-32E: 32 beams +10.67..-30.67 deg, 10 Hz (the nuScenes sensor at its default rate)."""
        return cls.from_spec("hdl32e")

    @classmethod
    def hdl64e(cls) -> SensorConfig:
        """Velodyne HDL-64E S2: 64 beams +2..-24.8 deg, 10 Hz, intensity 0..255 (the KITTI sensor
        as its ROS driver publishes it; KITTI's files scale reflectance to 0..1)."""
        return cls.from_spec("hdl64e")

    @classmethod
    def os0_32(cls) -> SensorConfig:
        """Ouster OS0-32: 32 beams about +44..-45 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os0_32")

    @classmethod
    def os0_64(cls) -> SensorConfig:
        """Ouster OS0-64: 64 beams about +46..-45 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os0_64")

    @classmethod
    def os0_128(cls) -> SensorConfig:
        """Ouster OS0-128: 128 beams about +46..-46 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os0_128")

    @classmethod
    def os1_32(cls) -> SensorConfig:
        """Ouster OS1-32: 32 beams +21.2..-21.2 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os1_32")

    @classmethod
    def os1_64(cls) -> SensorConfig:
        """Ouster OS1-64: 64 beams about +21..-21.4 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os1_64")

    @classmethod
    def os1_128(cls) -> SensorConfig:
        """Ouster OS1-128: 128 beams about +21..-21.8 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os1_128")

    @classmethod
    def os2_32(cls) -> SensorConfig:
        """Ouster OS2-32: 32 beams about +10.9..-10.5 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os2_32")

    @classmethod
    def os2_64(cls) -> SensorConfig:
        """Ouster OS2-64: 64 beams +11.25..-11.25 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os2_64")

    @classmethod
    def os2_128(cls) -> SensorConfig:
        """Ouster OS2-128: 128 beams about +10.8..-11.1 deg, 10 Hz, reflectivity 0..255."""
        return cls.from_spec("os2_128")

    @classmethod
    def pandar_xt32(cls) -> SensorConfig:
        """Hesai PandarXT-32: 32 beams +15..-16 deg every 1 deg, 10 Hz, intensity 0..255."""
        return cls.from_spec("pandar_xt32")

    @classmethod
    def pandar64(cls) -> SensorConfig:
        """Hesai Pandar64: 64 beams +14.9..-24.9 deg (dense near the horizon), 10 Hz, intensity 0..255."""
        return cls.from_spec("pandar64")

    @classmethod
    def from_spec(cls, name: str) -> SensorConfig:
        """The preset of a datasheet LiDAR of :data:`mptf_ros.sensors.lidar_specs.LIDAR_SPECS`: one row
        per beam, the field of view of its beams widened by half a beam spacing (each evenly
        spaced beam in the middle of its row), the presets' width and ranges."""
        from mptf_ros.sensors.lidar_specs import LIDAR_SPECS

        spec = LIDAR_SPECS[name]
        fov_up, fov_down = spec.row_fov
        return cls(name=name, height=spec.beams, fov_up=fov_up, fov_down=fov_down,
                   intensity_max=spec.intensity_max, scan_rate_hz=spec.scan_rate_hz)

    @classmethod
    def preset(cls, name: str) -> SensorConfig:
        """The preset called ``name``, one of :data:`SENSOR_PRESETS`."""
        if name not in SENSOR_PRESETS:
            raise ValueError(f"unknown sensor preset {name!r}; choose one of {', '.join(SENSOR_PRESETS)}")
        return getattr(cls, name)()

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SensorConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown SensorConfig fields: {sorted(unknown)}")
        return cls(**data)


def projection_sensor(model: SensorConfig, cloud: SensorConfig | None) -> SensorConfig:
    """The geometry a network's views of a cloud are projected with: the model's own grid (rows,
    columns, field of view, ranges: every LiDAR is seen through the grid the network was
    trained on) and the units of the cloud's sensor's intensity (``intensity_max``: KITTI's
    files 0..1, the drivers 0..255). ``cloud`` None: the model's geometry as it is. The one home
    of that rule, for the numpy and torch views, the training caches and the evaluation."""
    if cloud is None or cloud.intensity_max == model.intensity_max:
        return model
    return replace(model, intensity_max=cloud.intensity_max)


def beam_geometry(sensor: SensorConfig) -> dict[str, Any]:
    """What a model file records of each sensor it was trained on (``trained_sensors``): the
    preset's name, its beams (rows) and the edges of its field of view in degrees."""
    return {"name": sensor.name, "beams": int(sensor.height), "fov_up": float(sensor.fov_up),
            "fov_down": float(sensor.fov_down)}


#: Every sensor preset, the dataset presets first (each is ``SensorConfig.<name>()`` and
#: ``sensor: <name>``); the datasheet ones are described in :mod:`mptf_ros.sensors.lidar_specs`.
SENSOR_PRESETS: tuple[str, ...] = (
    "nuscenes", "kitti", "nclt",
    "vlp16", "vlp32c", "hdl32e", "hdl64e",
    "os0_32", "os0_64", "os0_128", "os1_32", "os1_64", "os1_128", "os2_32", "os2_64", "os2_128",
    "pandar_xt32", "pandar64",
)


def read_sensor_yaml(path: str | Path) -> SensorConfig:
    """The ``SensorConfig`` of a ``sensor.yaml`` (the file, or a folder holding one): its
    SensorConfig fields (optionally under a ``sensor`` key, over the named ``preset``'s), or
    only a ``preset``/``name`` naming a preset. ``ValueError`` with the file's name otherwise."""
    import yaml

    p = Path(path)
    if p.is_dir():
        p = p / "sensor.yaml"
    try:
        data = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ValueError(f"cannot read sensor file {p}: {err}") from err
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a mapping, got {type(data).__name__}")
    if isinstance(data.get("sensor"), dict):
        data = data["sensor"]
    known = {f.name for f in fields(SensorConfig)}
    values = {k: v for k, v in data.items() if k in known}
    preset = data.get("preset")
    try:
        if len(values) > 1:
            base = SensorConfig.preset(preset).to_dict() if preset else {}
            base.update(values)
            return SensorConfig.from_dict(base)
        name = preset or values.get("name")
        if not name:
            raise ValueError("neither SensorConfig fields nor a preset name")
        return SensorConfig.preset(str(name))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{p}: invalid sensor description: {err}") from err

