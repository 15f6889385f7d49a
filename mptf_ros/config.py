"""The configuration schemas of the nodes: the place recognizer's (shared by its ROS node and
replay) and the pose_graph node's (:class:`PoseGraphConfig`).

Every setting is a dataclass field with its default and a help line written here once. The
node declares one ROS parameter per field with the same name (``verification.icp`` for the
nested section) and type; ``mptf replay`` reads the same YAML (plain, or the node's
``ros__parameters`` form) and writes the config it used next to its results.
``config/place_recognizer.yaml`` holds exactly these defaults (a test checks it), as
``config/pose_graph.yaml`` holds :class:`PoseGraphConfig`'s; ``python -m mptf_ros.config_files``
writes both and the README's parameter tables. One set of rules checks both schemas.
"""

from __future__ import annotations

import math
import re
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from mptf_ros.poses import ODOM_TOLERANCE_S

__all__ = [
    "VerificationConfig",
    "RecognizerConfig",
    "PoseGraphConfig",
    "load_config",
    "config_from_dict",
    "flatten",
    "parameter_help",
    "unknown_parameters",
    "launch_overrides",
    "mode_defaults",
    "mode_dependent",
    "DESCRIPTORS",
    "MODES",
    "POSE_GRAPH_KERNELS",
    "ROS_PARAMETERS",
    "CANDIDATES_TOPIC",
]

DESCRIPTORS = ("mptf", "scan_context")
MODES = ("mapping", "localization")
INDEXES = ("flat", "ivf", "hnsw")
#: ``auto`` and the presets of ``sensors.sensor_config.SENSOR_PRESETS`` (kept here as names: the schema
#: imports nothing heavy; a test checks both lists agree).
SENSORS = ("auto", "nuscenes", "kitti", "nclt", "vlp16", "vlp32c", "hdl32e", "hdl64e", "os0_32", "os0_64", "os0_128",
           "os1_32", "os1_64", "os1_128", "os2_32", "os2_64", "os2_128", "pandar_xt32", "pandar64")
OVERFLOW_POLICIES = ("drop", "publish_unverified")
#: Loop kernels of the pose_graph node: ``pose_graph.ROBUST_KERNELS`` but ``gnc`` (batch only;
#: names kept here: the schema imports nothing heavy; a test checks both lists agree).
POSE_GRAPH_KERNELS = ("cauchy", "huber", "geman_mcclure", "tukey", "none")
#: The loop candidates' topic, published by the place_recognizer, read by pose_graph.
CANDIDATES_TOPIC = "/mptf/loop_candidates"
#: Parameters every rclpy node may be given besides its schema's.
ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")
# Verification defaults chosen on the synthetic drives (docs/verification-and-pose-graph.md).
COARSE_ITERATIONS = 15
COARSE_MIN_FITNESS = 0.5
FINE_ITERATIONS = 10
MIN_CONSTRAINT = 8.0
#: ROS graph names: tokens of letters, digits and underscores (not starting with a digit),
#: joined by single slashes; ``~`` for private names.
_TOPIC_RE = re.compile(r"^(~/|/)?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


def _f(default: Any, help: str, node_only: bool = False, *, low: float | None = None,  # noqa: A002 - field help
       high: float | None = None, choices: tuple[str, ...] | None = None, check: str | None = None,
       refused: dict[str, str] | None = None, mode_defaults: dict[str, Any] | None = None) -> Any:
    """A setting: its default, its help line and what values it accepts (``low``/``high``
    bounds for numbers, ``choices`` for strings, ``check``: ``topic``, ``topic_or_empty``,
    ``device``, ``pose6``, ``sigmas2``; ``refused``: value -> the reason given when it is
    refused). :func:`_validate` enforces them for every schema. ``mode_defaults``: mode ->
    the default in that ``mode`` (see :func:`mode_defaults`)."""
    meta = {"help": help, "node_only": node_only, "low": low, "high": high, "choices": choices, "check": check,
            "refused": refused, "mode_defaults": mode_defaults or {}}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class VerificationConfig:
    """Geometric verification of candidates (``mptf_ros.verification``)."""

    icp: bool = _f(
        True,
        "register the best candidates (max_candidates) with GICP from their yaw: fills x..qw and "
        "fitness and drops those that fail the checks; false: yaw only, pose and fitness NaN. Keyframes of a "
        "loaded map are checked against the clouds saved beside it (<map>.clouds/); without those, unverified (NaN pose)",
    )
    min_fitness: float = _f(0.5, "share of query points with a match point within inlier_distance needed to accept "
                            "(localization: scans up to 9 m apart, driven the other way, overlap less)", low=0.0, high=1.0,
                            mode_defaults={"localization": 0.4})
    inlier_distance: float = _f(0.5, "metres; a registered query point within this of a match point is an inlier",
                                low=0.01, high=10.0)
    voxel_size: float = _f(0.5, "metres; voxel grid of the keyframe clouds kept for registration", low=0.05, high=10.0)
    min_constraint: float = _f(
        MIN_CONSTRAINT,
        "weakest translation direction of the GICP Hessian per inlier needed to accept: refuses registrations "
        "that slide (a straight street of walls, a tunnel); 0: fitness only", low=0.0, high=1e6,
    )
    coarse_iterations: int = _f(COARSE_ITERATIONS, "GICP iterations at most on clouds of 3x voxel_size, before the "
                                "fine registration (0: fine only)", low=0, high=1000)
    coarse_min_fitness: float = _f(COARSE_MIN_FITNESS, "fitness a candidate needs after the coarse registration (inliers "
                                   "within twice inlier_distance) to be refined; below, it is rejected early", low=0.0, high=1.0)
    start_hypotheses: bool = _f(True, "also start GICP from the bird's-eye translation that overlays the clouds best, with the "
                                "signature yaw and its opposite (scans metres apart, other lane the other way); the best "
                                "coarse fitness wins")
    yaw_search: bool = _f(False, "when the coarse registration fails, search the yaw too (36 steps of 10 deg, each with its "
                          "bird's-eye translation) and register again: for localising in a map driven another way; "
                          "about 40 ms more per rejected candidate; the best 3 candidates of a keyframe only", mode_defaults={"localization": True})
    max_translation: float = _f(9.0, "metres; a registration that puts the two scans further apart is not the same place "
                                "(the loop radius of the evaluation): dropped; 0: no limit", low=0.0, high=1000.0)
    fine_iterations: int = _f(FINE_ITERATIONS, "GICP iterations at most on the voxel_size clouds", low=1, high=1000)
    max_clouds_in_memory: int = _f(2000, "keyframe clouds kept in memory; older ones are spilled to cache_dir",
                                   low=0, high=10_000_000)
    max_clouds_on_disk: int = _f(20000, "spilled keyframe clouds kept on disk (about 70 kB each); beyond, the oldest "
                                 "are deleted and their keyframes can no longer be verified", low=0, high=100_000_000)
    cache_dir: str = _f("", "folder for spilled keyframe clouds; empty: $MPTF_CACHE_DIR or ~/.cache/mptf_ros/keyframes")
    prepared_cache_mb: float = _f(256.0, "MB of keyframe clouds kept prepared for GICP (covariances, KD-tree: about "
                                  "1.3 MB a nuScenes keyframe); others are prepared again when matched", low=0.0, high=1e6)
    max_candidates: int = _f(2, "only the best this many candidates of a keyframe are registered (and can be published); "
                             "localization stops at the first that passes", low=1, high=100,
                             mode_defaults={"localization": 10})
    tracked_candidates: int = _f(3, "localization while localised (a verified pose in the last 10 keyframes): at most "
                                 "this many are checked, the map keyframe nearest the predicted pose first (added when "
                                 "the descriptor did not propose it), then the candidates within 20 m of it, nearest "
                                 "first, each from the predicted pose; lost, max_candidates", low=1, high=100)
    queue_size: int = _f(10, "keyframes waiting for verification at most (live node, replay --rate); beyond, the "
                         "oldest waiting keyframe is handled by on_overflow", low=1, high=100_000)
    on_overflow: str = _f("drop", "drop: the oldest waiting keyframe's candidates are dropped | publish_unverified: "
                          "published without a pose (NaN); counted either way", choices=OVERFLOW_POLICIES)


@dataclass
class RecognizerConfig:
    """Settings of the node and of ``mptf replay`` (names = the node's ROS parameters)."""

    # -- input ---------------------------------------------------------------------------
    cloud_topic: str = _f("/points", "sensor_msgs/PointCloud2 input (sensor-data QoS)", node_only=True, check="topic")
    odom_topic: str = _f(
        "",
        "nav_msgs/Odometry matched to clouds by stamp (poses for distance keyframes, markers, localization tracking); "
        "empty: none",
        node_only=True, check="topic_or_empty",
    )
    odom_tolerance_s: float = _f(ODOM_TOLERANCE_S, "seconds; the largest stamp gap between a cloud and its odometry pose",
                                 low=0.0, high=10.0)
    initial_pose_topic: str = _f(
        "", "geometry_msgs/PoseWithCovarianceStamped input in localization (frame map_frame): where the robot is, "
        "e.g. /initialpose from RViz's 2D Pose Estimate; tracking starts from it; empty: none",
        node_only=True, check="topic_or_empty")
    lidar_to_base: list[float] = _f(
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        "x, y, z (m), roll, pitch, yaw (rad) of the LiDAR in the odometry's child (base) frame; "
        "LiDAR pose = odometry pose * this; candidate poses are given in the base frame", check="pose6",
    )
    intensity_field: str = _f("auto", "PointCloud2 field read as intensity; auto: reflectivity where a cloud has it "
                              "(ouster-ros: its intensity is the signal in photon counts), else intensity; "
                              "empty: geometry only")
    sensor: str = _f("auto", "sensor preset (docs/sensors.md); auto: detected from the first clouds "
                     "(rings, elevations, intensity range), and with mptf the shipped model that fits it",
                     choices=SENSORS)
    min_points: int = _f(1000, "clouds with fewer points within the sensor's range are skipped and counted, never inserted",
                         low=0, high=10_000_000)
    min_extent: float = _f(5.0, "metres; a cloud whose points (90th percentile of the horizontal range) do not reach this "
                           "far is degenerate (a blocked or covered LiDAR): skipped and counted, never inserted",
                           low=0.0, high=100.0)
    min_occupied_cells: int = _f(200, "a cloud covering fewer 1 m x 1 m cells seen from above is degenerate: skipped "
                                 "and counted, never inserted", low=0, high=1_000_000)
    # -- descriptor ----------------------------------------------------------------------
    descriptor: str = _f("mptf", "mptf (the TorchScript network) | scan_context (training free)",
                         choices=DESCRIPTORS)
    model_path: str = _f("", "TorchScript model of the mptf descriptor; empty: the shipped model that fits the sensor "
                         "(models/mptf_synthetic.pt: nuScenes, HDL-32E, VLP-16/32C, Pandar64/XT32, Ouster OS0/OS1/OS2; "
                         "mptf_synthetic_kitti.pt: KITTI, HDL-64E; docs/sensors.md)")
    device: str = _f("auto", "torch device of the mptf descriptor: auto (cuda when present, else cpu) | cpu | cuda",
                     check="device")
    cpu_threads: int = _f(0, "torch CPU threads of the mptf descriptor; 0: the cores, one fewer when verification.icp (the GICP worker's)",
                          low=0, high=256)
    # -- search --------------------------------------------------------------------------
    mode: str = _f("mapping", "mapping: query, then insert | localization: query the loaded database only", choices=MODES)
    top_k: int = _f(5, "candidates per keyframe at most, best first", low=1, high=100, mode_defaults={"localization": 10})
    distance_threshold: float = _f(
        -1.0, "accept a match under this descriptor distance; negative: the descriptor's default (mptf: the model file's, "
        "1.0 for the shipped nuScenes file, 1.1 for the KITTI one, else 0.8; scan_context 0.2), widened by 1.25 in localization (verification "
        "decides) and by 1.4 there in a map of another sensor"
    )
    exclude_recent_s: float = _f(30.0, "seconds; entries newer than this before the query are not matched",
                                 low=0.0, high=1e9)
    exclude_recent_frames: int = _f(50, "the newest keyframes inserted are not matched either", low=0, high=1_000_000_000)
    index: str = _f("flat", "FAISS index: flat (exact) | ivf | hnsw (large maps)", choices=INDEXES)
    publish_unverified: bool = _f(
        True, "with verification.icp, publish a candidate that could not be checked (no cloud of its match kept or "
        "saved with the map, an unreadable one, no verification worker) without a pose (NaN); false: drop it; "
        "counted in unverified either way", mode_defaults={"localization": False},
    )
    # -- keyframes and database ----------------------------------------------------------
    keyframe_every_n: int = _f(1, "every n-th usable cloud is a keyframe (without poses)", low=1, high=1_000_000)
    keyframe_distance: float = _f(
        0.0, "metres; with poses, a cloud is a keyframe after travelling this far (0: use keyframe_every_n)",
        low=0.0, high=10_000.0,
    )
    database_path: str = _f("", "descriptor database file, loaded at start if it exists and saved; empty: in memory")
    save_every_n_keyframes: int = _f(100, "also save the database every n keyframes (0: only on shutdown and service)",
                                     low=0, high=1_000_000_000)
    # -- outputs -------------------------------------------------------------------------
    candidates_topic: str = _f(CANDIDATES_TOPIC, "std_msgs/Float64MultiArray loop candidates (README, message layout); "
                               "a relative name is resolved in the node's namespace", node_only=True, check="topic")
    markers_topic: str = _f("/mptf/loop_markers", "visualization_msgs/MarkerArray of the loop closures (with "
                            "odom_topic and publish_markers)", node_only=True, check="topic")
    map_pose_topic: str = _f("/mptf/map_pose", "geometry_msgs/PoseWithCovarianceStamped: in localization mode, the "
                             "robot's (base) pose in the map for every keyframe with a verified candidate (remap it to "
                             "/initialpose for Nav2)", node_only=True, check="topic")
    map_frame: str = _f("map", "frame_id of the map poses: the frame of the map's keyframe poses", node_only=True)
    lio_sam_compat: bool = _f(
        False, "also publish lio_loop/loop_closure_detection: [query_stamp, match_stamp] (LIO-SAM)", node_only=True
    )
    publish_markers: bool = _f(True, "publish /mptf/loop_markers (MarkerArray) when poses are known", node_only=True)
    publish_diagnostics: bool = _f(True, "publish /diagnostics every diagnostics_period_s", node_only=True)
    diagnostics_period_s: float = _f(1.0, "seconds between /diagnostics messages", node_only=True, low=0.05, high=60.0)
    log_throttle_s: float = _f(5.0, "seconds between repeated warnings about bad or sparse clouds", node_only=True,
                               low=0.0, high=3600.0)
    verification: VerificationConfig = field(default_factory=VerificationConfig, metadata={"help": "GICP check"})

    def __post_init__(self) -> None:
        if isinstance(self.verification, dict):
            self.verification = _build(VerificationConfig, self.verification, "verification")
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad setting (one line, the same for the node,
        ``mptf replay`` and the Python API)."""
        _validate(self)

    @property
    def threshold(self) -> float | None:
        """``distance_threshold``, or ``None`` for the descriptor's default."""
        return None if self.distance_threshold < 0 else float(self.distance_threshold)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def replace(self, **changes: Any) -> RecognizerConfig:
        """A copy with some settings changed (nested: ``verification={"icp": False}``)."""
        data = self.to_dict()
        for key, value in changes.items():
            if key == "verification" and isinstance(value, dict):
                data["verification"].update(value)
            else:
                data[key] = value
        return config_from_dict(data)


@dataclass
class PoseGraphConfig:
    """Settings of the ``pose_graph`` node (names = its ROS parameters)."""

    odom_topic: str = _f("/odom", "nav_msgs/Odometry input (best-effort subscription: takes reliable and best-effort "
                         "publishers)", check="topic")
    candidates_topic: str = _f(CANDIDATES_TOPIC, "std_msgs/Float64MultiArray loop candidates (README, message layout)",
                               check="topic")
    path_topic: str = _f("/mptf/optimized_path", "nav_msgs/Path of the optimised keyframes (transient local)",
                         check="topic")
    markers_topic: str = _f("/mptf/pose_graph_markers", "visualization_msgs/MarkerArray: loop closures on the "
                            "optimised path", check="topic")
    frame_id: str = _f("", "frame of the published path, markers and map; empty: map_frame")
    min_fitness: float = _f(0.3, "candidates need a registration fitness of at least this (NaN fails); 0: any "
                            "candidate with a pose", low=0.0, high=1.0)
    max_loops_per_query: int = _f(1, "loop factors taken from one candidate message at most, best first", low=1, high=100)
    robust_kernel: str = _f("cauchy", f"loop factor kernel: {' | '.join(POSE_GRAPH_KERNELS)}", choices=POSE_GRAPH_KERNELS,
                            refused={"gnc": "is a batch method; the node runs iSAM2: use cauchy, huber, ..."})
    robust_param: float = _f(1.0, "kernel width in sigmas of the loop noise", low=0.001, high=1000.0)
    odometry_sigmas: list[float] = _f([0.1, 0.01], "standard deviation of one odometry step between keyframes: "
                                      "metres, radians", check="sigmas2")
    loop_sigmas: list[float] = _f([0.2, 0.02], "standard deviation of a loop closure: metres, radians", check="sigmas2")
    keyframe_distance: float = _f(1.0, "metres travelled between graph keyframes", low=0.01, high=10_000.0)
    keyframe_angle: float = _f(0.2, "radians turned between graph keyframes", low=0.001, high=math.pi)
    publish_every_n_keyframes: int = _f(10, "publish the path every n new keyframes (always after a loop)",
                                        low=1, high=1_000_000_000)
    trajectory_path: str = _f("", "write the optimised trajectory here (TUM format) on shutdown; empty: do not")
    map_frame: str = _f("map", "frame of the corrected odometry and parent of the map-to-odom correction")
    map_to_odom_topic: str = _f("/mptf/map_to_odom", "geometry_msgs/TransformStamped map -> odometry frame, one per "
                                "odometry message", check="topic")
    corrected_odom_topic: str = _f("/mptf/odometry", "nav_msgs/Odometry: every odometry message corrected by the "
                                   "newest map-to-odom", check="topic")
    publish_tf: bool = _f(True, "also broadcast map -> odometry frame on TF (when tf2_ros is importable)")
    map_topic: str = _f("/mptf/map", "sensor_msgs/PointCloud2 of the optimised keyframe centres (transient local)",
                        check="topic")
    map_path: str = _f("map.ply", "PLY file the ~/save_map service writes (optimised keyframe centres)")
    # -- what the node refuses (docs/verification-and-pose-graph.md, the pose_graph node) --
    max_loop_translation: float = _f(30.0, "skip a candidate whose T_match_query moves further than this (m): a loop "
                                     "claims one place (the recognizer verifies up to 9 m)", low=0.1, high=1e6)
    loop_gate_chi2: float = _f(40.0, "skip a loop whose squared Mahalanobis distance from the graph's estimate (its "
                               "covariance plus loop_sigmas, 6 dof) exceeds this; 40: a chance under 1e-6 for a loop "
                               "the model explains; 0: no gate", low=0.0, high=1e9)
    max_loops_per_second: float = _f(10.0, "loops taken a second at most (a burst of one second's worth); the excess "
                                     "is skipped and counted; 0: no limit", low=0.0, high=1e6)
    publish_diagnostics: bool = _f(True, "publish /diagnostics (counters of what was skipped) every "
                                   "diagnostics_period_s")
    diagnostics_period_s: float = _f(1.0, "seconds between /diagnostics messages", low=0.05, high=60.0)
    log_throttle_s: float = _f(5.0, "seconds between repeated warnings about skipped messages", low=0.0, high=3600.0)

    def __post_init__(self) -> None:
        _validate(self)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _validate(section: Any, prefix: str = "") -> None:
    """Check (and normalise) every setting of a schema instance, nested sections with a dotted
    prefix; ``ValueError`` naming the first bad one."""
    for f in fields(section):
        value = getattr(section, f.name)
        if is_dataclass(value):
            continue
        default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
        setattr(section, f.name, _check_value(prefix + f.name, value, default, f.metadata))
    for f in fields(section):
        value = getattr(section, f.name)
        if is_dataclass(value):
            _validate(value, f"{prefix}{f.name}.")


def _sections(cfg: Any, prefix: str = "") -> list[tuple[Any, str]]:
    """``(section, dotted prefix)`` of a schema instance and its nested sections, outer first."""
    out = [(cfg, prefix)]
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if is_dataclass(value):
            out += _sections(value, f"{prefix}{f.name}.")
    return out


def _check_value(name: str, value: Any, default: Any, meta: Any) -> Any:
    """``value`` checked against its field's type and constraints; returns it normalised."""
    value = _coerce(value, default, name)
    low, high, choices, check = meta.get("low"), meta.get("high"), meta.get("choices"), meta.get("check")
    refused = meta.get("refused") or {}
    if isinstance(value, str) and value in refused:
        raise ValueError(f"{name} {value} {refused[value]}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value}")
        if (low is not None and value < low) or (high is not None and value > high):
            raise ValueError(f"{name} must lie in [{low:g}, {high:g}], got {value:g}")
    if choices is not None and value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
    if (check in ("topic", "topic_or_empty") and not (check == "topic_or_empty" and value == "")
            and not _TOPIC_RE.match(value)):
        raise ValueError(f"{name} {value!r} is not a valid ROS topic name (letters, digits, _ and single /, "
                         "no token starting with a digit)")
    if check == "device" and value not in ("auto", "cpu", "cuda") and not re.fullmatch(r"cuda:\d+", value):
        raise ValueError(f"{name} must be auto, cpu or cuda[:N], got {value!r}")
    if check == "pose6" and (len(value) != 6 or not all(math.isfinite(v) for v in value)):
        raise ValueError(f"{name} must be 6 finite numbers x, y, z, roll, pitch, yaw, got {value}")
    if check == "sigmas2" and (len(value) != 2 or not all(math.isfinite(v) and v > 0 for v in value)):
        raise ValueError(f"{name} must be 2 positive finite numbers (metres, radians), got {value}")
    return value


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValueError(f"unknown {where + ' ' if where else ''}settings {sorted(unknown)}; known: {sorted(known)}")
    values = {}
    for name, value in data.items():
        default = known[name].default
        if default is MISSING:
            default = known[name].default_factory()  # type: ignore[misc]
        values[name] = _coerce(value, default, f"{where}.{name}" if where else name)
    return cls(**values)


def _coerce(value: Any, default: Any, name: str) -> Any:
    if is_dataclass(default):
        if not isinstance(value, dict):
            raise ValueError(f"{name} must be a mapping, got {value!r}")
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name} must be a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r}")
        return value
    if isinstance(default, list):
        if not isinstance(value, (list, tuple)) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise ValueError(f"{name} must be a list of numbers, got {value!r}")
        return [float(v) for v in value]
    return value


def config_from_dict(data: dict[str, Any], schema: type = RecognizerConfig) -> Any:
    """Build a ``schema`` (:class:`RecognizerConfig`, :class:`PoseGraphConfig`) from a mapping
    (plain or ROS ``<node>: ros__parameters:`` form); dotted keys (``verification.icp``) are
    nested. A setting the mapping does not give takes its default for the given ``mode``
    (:func:`mode_defaults`). Unknown names and bad values raise ``ValueError`` (one line)."""
    data = _unwrap_ros(dict(data))
    nested: dict[str, Any] = {}
    for key, value in data.items():
        if "." in key:
            head, tail = key.split(".", 1)
            nested.setdefault(head, {})[tail] = value
        elif isinstance(value, dict):
            nested.setdefault(key, {}).update(value)
        else:
            nested[key] = value
    if schema is RecognizerConfig and isinstance(nested.get("mode", "mapping"), str):
        for name, value in mode_defaults(nested.get("mode", "mapping")).items():
            head, _, tail = name.partition(".")
            section = nested.setdefault(head, {}) if tail else nested
            section.setdefault(tail or head, value)
    return _build(schema, nested, "")


def mode_defaults(mode: str, schema: type = RecognizerConfig) -> dict[str, Any]:
    """``{parameter name: default}`` of the settings whose default depends on ``mode``
    (``localization`` brings its own: a map is queried, never extended, so its candidates must
    be verified to be of use); a setting given explicitly always wins over these."""
    out: dict[str, Any] = {}
    for section, prefix in _sections(schema()):
        for f in fields(section):
            by_mode = f.metadata.get("mode_defaults") or {}
            if mode in by_mode:
                out[prefix + f.name] = by_mode[mode]
    return out


def mode_dependent(schema: type = RecognizerConfig) -> dict[str, dict[str, Any]]:
    """``{parameter name: {mode: default}}`` of every setting with a mode default."""
    out: dict[str, dict[str, Any]] = {}
    for section, prefix in _sections(schema()):
        for f in fields(section):
            if f.metadata.get("mode_defaults"):
                out[prefix + f.name] = dict(f.metadata["mode_defaults"])
    return out


def _unwrap_ros(data: dict[str, Any]) -> dict[str, Any]:
    if len(data) == 1:
        (only,) = data.values()
        if isinstance(only, dict) and "ros__parameters" in only:
            return dict(only["ros__parameters"])
    return data


def load_config(path: str | Path | None = None, **overrides: Any) -> RecognizerConfig:
    """The config from a YAML file (plain or the node's form) with ``overrides`` on top (a
    nested section as a mapping: ``verification={"icp": False}``); what neither gives takes
    its default for the resulting ``mode``."""
    import yaml

    data: dict[str, Any] = {}
    if path is not None:
        try:
            loaded = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError) as err:
            raise ValueError(f"cannot read config {path}: {err}") from err
        if loaded is not None and not isinstance(loaded, dict):
            raise ValueError(f"config {path} must be a mapping of settings")
        data = _unwrap_ros(loaded or {})
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return config_from_dict(data)


def flatten(cfg: Any) -> dict[str, Any]:
    """``{parameter name: value}`` with dotted names for the nested section (ROS parameters)."""
    out: dict[str, Any] = {}
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if is_dataclass(value):
            for g in fields(value):
                out[f"{f.name}.{g.name}"] = getattr(value, g.name)
        else:
            out[f.name] = value
    return out


def parameter_help(schema: type = RecognizerConfig) -> dict[str, str]:
    """``{parameter name: help line}`` for every setting of ``schema`` (dotted for a nested
    section)."""
    out: dict[str, str] = {}
    for section, prefix in _sections(schema()):
        for f in fields(section):
            if not is_dataclass(getattr(section, f.name)):
                out[prefix + f.name] = f.metadata["help"]
    return out


def unknown_parameters(given: Any, schema: type = RecognizerConfig) -> list[str]:
    """The names in ``given`` (the parameters a node was started with) that are neither
    ``schema``'s nor every rclpy node's (:data:`ROS_PARAMETERS`, ``qos_overrides.*``), sorted."""
    known = set(flatten(schema())) | set(ROS_PARAMETERS)
    return sorted(n for n in set(given) - known if not n.startswith("qos_overrides."))


def launch_overrides(defaults: Any, given: Any) -> dict[str, Any]:
    """The parameters a launch file forwards: those of ``defaults`` (flattened names) found in
    ``given`` (``context.launch_configurations``: the strings given on the command line),
    typed like their defaults. Parameters not given are left to the params file."""
    import yaml

    out: dict[str, Any] = {}
    for name, default in flatten(defaults).items():
        if name not in given:
            continue
        text = str(given[name])
        if isinstance(default, str):
            out[name] = text
            continue
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ValueError(f"launch argument {name}:={text} is not a value: {err}") from err
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(default, list) and isinstance(value, list):
            value = [float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in value]
        out[name] = value
    config_from_dict({**flatten(defaults), **out}, type(defaults))  # refused here with the schema's one line
    return out
