"""The one config schema: every setting typed, bounded and refused with one line naming it."""

from __future__ import annotations

import math

import pytest

from mptf_ros.config import RecognizerConfig, config_from_dict, flatten, load_config

# Each of these once reached the node: a segfault, every candidate rejected or accepted, a
# 12x slowdown, or a 20-line traceback (issue: hardening, item 4).
REFUSED = [
    ({"cpu_threads": 100000}, "cpu_threads must lie in"),
    ({"cpu_threads": -1}, "cpu_threads must lie in"),
    ({"verification": {"voxel_size": math.nan}}, "verification.voxel_size must be a finite number"),
    ({"verification": {"voxel_size": math.inf}}, "verification.voxel_size must be a finite number"),
    ({"verification": {"voxel_size": 1e-6}}, r"verification.voxel_size must lie in \[0.05, 10\]"),
    ({"verification": {"inlier_distance": math.nan}}, "verification.inlier_distance must be a finite number"),
    ({"verification": {"inlier_distance": math.inf}}, "verification.inlier_distance must be a finite number"),
    ({"verification": {"min_fitness": 1.5}}, "verification.min_fitness must lie in"),
    ({"verification": {"on_overflow": "ignore"}}, "verification.on_overflow must be one of drop, publish_unverified"),
    ({"verification": {"queue_size": 0}}, "verification.queue_size must lie in"),
    ({"cloud_topic": ""}, "cloud_topic '' is not a valid ROS topic name"),
    ({"cloud_topic": "bad topic!"}, "cloud_topic 'bad topic!' is not a valid ROS topic name"),
    ({"cloud_topic": "/points//x"}, "is not a valid ROS topic name"),
    ({"cloud_topic": "/3d/points"}, "is not a valid ROS topic name"),
    ({"odom_topic": "odom "}, "odom_topic 'odom ' is not a valid ROS topic name"),
    ({"exclude_recent_s": math.nan}, "exclude_recent_s must be a finite number"),
    ({"exclude_recent_s": -1.0}, "exclude_recent_s must lie in"),
    ({"distance_threshold": math.nan}, "distance_threshold must be a finite number"),
    ({"distance_threshold": math.inf}, "distance_threshold must be a finite number"),
    ({"min_extent": -2.0}, "min_extent must lie in"),
    ({"top_k": 0}, "top_k must lie in"),
    ({"top_k": 2.5}, "top_k must be an integer"),
    ({"top_k": True}, "top_k must be an integer"),
    ({"lidar_to_base": [0.0, 0.0, math.nan, 0.0, 0.0, 0.0]}, "lidar_to_base must be 6 finite numbers"),
    ({"lidar_to_base": ["a", 0, 0, 0, 0, 0]}, "lidar_to_base must be a list of numbers"),
    ({"device": "gpu"}, "device must be auto, cpu or cuda"),
    ({"sensor": "velodyne"}, "sensor must be one of"),
    ({"descriptor": "pointnetvlad"}, "descriptor must be one of mptf, scan_context"),
    ({"index": "lsh"}, "index must be one of flat, ivf, hnsw"),
    ({"descriptr": "scan_context"}, "unknown settings \\[.descriptr.\\]"),
    ({"verification": {"voxel": 0.5}}, "unknown verification settings"),
]


@pytest.mark.parametrize("settings,message", REFUSED, ids=[m.split(" ")[0] + "-" + str(i) for i, (_, m) in enumerate(REFUSED)])
def test_bad_settings_are_refused_with_one_line(settings: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message) as err:
        config_from_dict(settings)
    assert "\n" not in str(err.value)


def test_the_same_rules_hold_for_the_constructor_replace_and_yaml(tmp_path) -> None:  # noqa: ANN001
    with pytest.raises(ValueError, match="cpu_threads must lie in"):
        RecognizerConfig(cpu_threads=100000)
    with pytest.raises(ValueError, match="verification.voxel_size must be a finite number"):
        RecognizerConfig().replace(verification={"voxel_size": math.nan})
    path = tmp_path / "bad.yaml"
    path.write_text("/**:\n  ros__parameters:\n    cloud_topic: 'bad topic!'\n")
    with pytest.raises(ValueError, match="not a valid ROS topic name"):
        load_config(path)


def test_good_values_pass_and_keep_their_types() -> None:
    cfg = config_from_dict({"cloud_topic": "velodyne_points", "odom_topic": "/robot/odom", "cpu_threads": 2,
                            "exclude_recent_s": 10, "lidar_to_base": [0, 0, 1, 0, 0, 0],
                            "verification.voxel_size": 0.3, "verification.on_overflow": "publish_unverified"})
    assert cfg.exclude_recent_s == 10.0 and isinstance(cfg.exclude_recent_s, float)
    assert cfg.lidar_to_base == [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    assert cfg.verification.voxel_size == 0.3 and cfg.verification.on_overflow == "publish_unverified"
    assert config_from_dict(flatten(cfg)) == cfg


def test_the_readme_parameter_table_is_the_schema() -> None:
    from pathlib import Path

    from mptf_ros.config import parameter_table

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert parameter_table() in readme, "README parameter table out of date: run python -m mptf_ros.config"


def test_the_schema_knows_every_sensor_preset() -> None:
    from mptf_ros.config import SENSORS
    from mptf_ros.projection import SENSOR_PRESETS

    assert SENSORS == ("auto", *SENSOR_PRESETS)
