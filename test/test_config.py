"""The one config schema: every setting typed, bounded and refused with one line naming it."""

from __future__ import annotations

import math

import pytest

from mptf_ros.config import PoseGraphConfig, RecognizerConfig, config_from_dict, flatten, load_config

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

    from mptf_ros.config_files import POSE_GRAPH_DOC, POSE_GRAPH_TABLE_MARK, parameter_table

    repo = Path(__file__).resolve().parents[1]
    readme = (repo / "README.md").read_text()
    assert parameter_table() in readme, "README parameter table out of date: run python -m mptf_ros.config_files"
    assert POSE_GRAPH_TABLE_MARK + "\n" + parameter_table(PoseGraphConfig) in (repo / POSE_GRAPH_DOC).read_text(), \
        f"{POSE_GRAPH_DOC} pose_graph parameter table out of date: run python -m mptf_ros.config_files"


def test_the_committed_generated_files_are_what_the_schemas_generate(tmp_path) -> None:  # noqa: ANN001
    """``python -m mptf_ros.config_files`` on a copy of the README and config/ changes nothing: both
    YAML files and both README tables are the schemas' (and neither table overwrites the other)."""
    import shutil
    from pathlib import Path

    from mptf_ros.config_files import POSE_GRAPH_DOC, write_generated_files

    repo = Path(__file__).resolve().parents[1]
    shutil.copy(repo / "README.md", tmp_path / "README.md")
    (tmp_path / "config").mkdir()
    (tmp_path / "docs").mkdir()
    shutil.copy(repo / POSE_GRAPH_DOC, tmp_path / POSE_GRAPH_DOC)
    written = write_generated_files(tmp_path)
    assert {p.relative_to(tmp_path).as_posix() for p in written} == {
        "README.md", "config/place_recognizer.yaml", "config/pose_graph.yaml", POSE_GRAPH_DOC}
    for path in written:
        rel = path.relative_to(tmp_path)
        assert path.read_text() == (repo / rel).read_text(), f"{rel} out of date: run python -m mptf_ros.config_files"


# -- the pose_graph node's schema ---------------------------------------------------------

POSE_GRAPH_REFUSED = [
    ({"robust_kernel": "gnc"}, "robust_kernel gnc is a batch method; the node runs iSAM2: use cauchy, huber"),
    ({"robust_kernel": "welsch"}, "robust_kernel must be one of cauchy, huber, geman_mcclure, tukey, none"),
    ({"min_fitness": 1.5}, r"min_fitness must lie in \[0, 1\]"),
    ({"min_fitness": -0.1}, "min_fitness must lie in"),
    ({"min_fitness": math.nan}, "min_fitness must be a finite number"),
    ({"odometry_sigmas": [0.1]}, "odometry_sigmas must be 2 positive finite numbers"),
    ({"odometry_sigmas": [0.1, 0.01, 0.1]}, "odometry_sigmas must be 2 positive finite numbers"),
    ({"loop_sigmas": [0.2, 0.0]}, "loop_sigmas must be 2 positive finite numbers"),
    ({"loop_sigmas": [-0.2, 0.02]}, "loop_sigmas must be 2 positive finite numbers"),
    ({"loop_sigmas": [math.inf, 0.02]}, "loop_sigmas must be 2 positive finite numbers"),
    ({"loop_sigmas": [math.nan, 0.02]}, "loop_sigmas must be 2 positive finite numbers"),
    ({"loop_sigmas": ["a", 0.02]}, "loop_sigmas must be a list of numbers"),
    ({"keyframe_distance": 0.0}, "keyframe_distance must lie in"),
    ({"keyframe_distance": -1.0}, "keyframe_distance must lie in"),
    ({"keyframe_angle": 0.0}, "keyframe_angle must lie in"),
    ({"robust_param": 0.0}, "robust_param must lie in"),
    ({"max_loops_per_query": 0}, "max_loops_per_query must lie in"),
    ({"publish_every_n_keyframes": 0}, "publish_every_n_keyframes must lie in"),
    ({"publish_every_n_keyframes": 2.5}, "publish_every_n_keyframes must be an integer"),
    ({"publish_tf": "yes"}, "publish_tf must be true or false"),
    ({"odom_topic": ""}, "odom_topic '' is not a valid ROS topic name"),
    ({"candidates_topic": "/mptf//loop_candidates"}, "candidates_topic .* is not a valid ROS topic name"),
    ({"path_topic": "bad topic!"}, "path_topic 'bad topic!' is not a valid ROS topic name"),
    ({"markers_topic": "/3d/markers"}, "markers_topic .* is not a valid ROS topic name"),
    ({"map_to_odom_topic": "a b"}, "map_to_odom_topic .* is not a valid ROS topic name"),
    ({"corrected_odom_topic": "/x-y"}, "corrected_odom_topic .* is not a valid ROS topic name"),
    ({"map_topic": "/map "}, "map_topic .* is not a valid ROS topic name"),
    ({"keyframe_distanse": 2.0}, "unknown settings \\[.keyframe_distanse.\\]"),
]


@pytest.mark.parametrize("settings,message", POSE_GRAPH_REFUSED,
                         ids=[m.split(" ")[0] + "-" + str(i) for i, (_, m) in enumerate(POSE_GRAPH_REFUSED)])
def test_bad_pose_graph_settings_are_refused_with_one_line(settings: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message) as err:
        config_from_dict(settings, PoseGraphConfig)
    assert "\n" not in str(err.value)
    if not message.startswith("unknown"):  # the constructor: the same rules
        with pytest.raises(ValueError, match=message):
            PoseGraphConfig(**settings)  # type: ignore[arg-type]


def test_pose_graph_defaults_and_good_values() -> None:
    cfg = PoseGraphConfig()
    assert (cfg.odom_topic, cfg.min_fitness, cfg.max_loops_per_query, cfg.robust_kernel) == ("/odom", 0.3, 1, "cauchy")
    assert cfg.odometry_sigmas == [0.1, 0.01] and cfg.loop_sigmas == [0.2, 0.02] and cfg.publish_tf is True
    good = config_from_dict({"/**": {"ros__parameters": {"keyframe_distance": 2, "loop_sigmas": [1, 2],
                                                          "robust_kernel": "huber", "odom_topic": "kiss/odometry"}}},
                            PoseGraphConfig)
    assert good.keyframe_distance == 2.0 and isinstance(good.keyframe_distance, float)
    assert good.loop_sigmas == [1.0, 2.0] and good.robust_kernel == "huber"
    assert config_from_dict(flatten(good), PoseGraphConfig) == good


def test_pose_graph_kernels_are_the_graphs_but_gnc() -> None:
    from mptf_ros.config import POSE_GRAPH_KERNELS
    from mptf_ros.mapping.pose_graph import ROBUST_KERNELS

    assert tuple(k for k in ROBUST_KERNELS if k != "gnc") == POSE_GRAPH_KERNELS


def test_the_pose_graph_yaml_loads_as_the_defaults() -> None:
    from pathlib import Path

    import yaml

    from mptf_ros.config import parameter_help

    text = (Path(__file__).resolve().parents[1] / "config" / "pose_graph.yaml").read_text()
    assert config_from_dict(yaml.safe_load(text), PoseGraphConfig) == PoseGraphConfig()
    lines = text.splitlines()
    for name, help_line in parameter_help(PoseGraphConfig).items():
        idx = next(i for i, ln in enumerate(lines) if ln.strip().startswith(f"{name}:"))
        assert lines[idx - 1].strip() == f"# {help_line}", name


def test_launch_overrides_and_unknown_parameters_follow_the_pose_graph_schema() -> None:
    from mptf_ros.config import launch_overrides, unknown_parameters

    given = {"params_file": "/x.yaml", "keyframe_distance": "2", "loop_sigmas": "[0.3, 0.03]", "robust_kernel": "huber"}
    assert launch_overrides(PoseGraphConfig(), given) == {"robust_kernel": "huber", "loop_sigmas": [0.3, 0.03],
                                                          "keyframe_distance": 2.0}
    with pytest.raises(ValueError, match="robust_kernel gnc is a batch method"):
        launch_overrides(PoseGraphConfig(), {"robust_kernel": "gnc"})
    assert unknown_parameters({"keyframe_distanse": 1, "use_sim_time": True, "qos_overrides./odom.depth": 5,
                               "min_fitness": 0.5}, PoseGraphConfig) == ["keyframe_distanse"]
    assert unknown_parameters({"min_fitness": 0.5}) == ["min_fitness"]  # not a place_recognizer parameter


def test_the_schema_knows_every_sensor_preset() -> None:
    from mptf_ros.config import SENSORS
    from mptf_ros.sensors.sensor_config import SENSOR_PRESETS

    assert ("auto", *SENSOR_PRESETS) == SENSORS
