"""Evaluation: retrieval and Scan Context distances against loop oracles, the synthetic and
causal (KITTI 00) protocol splits, and `mptf evaluate` end to end on a tiny synthetic root."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.datasets.base import Sequence
from mptf_ros.datasets.splits import causal_split
from mptf_ros.datasets.synthetic import read_synthetic, synthetic_splits
from mptf_ros.descriptors.scan_context import ScanContextDescriptor, sc_distance_matrix
from mptf_ros.evaluation.evaluate import SplitRanker, evaluate_split, report
from mptf_ros.evaluation.ground_truth import CATEGORIES, allowed_database, ground_truth, query_categories, rank_database
from mptf_ros.sensors.sensor_config import SensorConfig

NARROW = dataclasses.replace(SensorConfig.nuscenes(), name="narrow", width=128)
REQUIRED = ("recall@1", "recall@5", "recall@10", "recall@20", "max_f1", "auc", "queries")


@pytest.fixture(scope="module")
def town_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three sessions of 40 keyframes (every 10th scan) of town 5: revisits in both directions
    and with a lateral offset."""
    import yaml

    from mptf_ros.world import Town, simulate_drive, write_kitti

    root = tmp_path_factory.mktemp("town5")
    town = Town.generate(5)
    for k in range(3):
        frs = simulate_drive(town, "nuscenes", 40, session=k, stride=10, traffic=False)
        write_kitti(root / f"session_{k}", frs, SensorConfig.nuscenes())
        (root / f"session_{k}" / "sensor.yaml").write_text(yaml.safe_dump({"preset": "nuscenes", **NARROW.to_dict()}))
    return root


def test_rank_database_matches_a_loop(rng: np.random.Generator) -> None:
    dist = np.round(rng.random((30, 12)), 1)  # many ties: broken by column
    allowed = rng.random((30, 12)) < 0.6
    cols, vals = rank_database(dist, 5, allowed)
    for q in range(30):
        order = sorted((dist[q, j], j) for j in range(12) if allowed[q, j])[:5]
        expect = [j for _, j in order] + [-1] * (5 - len(order))
        assert cols[q].tolist() == expect
        np.testing.assert_allclose(vals[q, : len(order)], [d for d, _ in order])
        assert np.all(np.isinf(vals[q, len(order):]))
    with pytest.raises(ValueError, match="k must be"):
        rank_database(dist, 0)


def test_sc_distance_matrix_matches_the_pairwise_loop(rng: np.random.Generator) -> None:
    from mptf_ros.descriptors.scan_context import sc_distance

    q = rng.random((4, 20, 60)) * (rng.random((4, 1, 60)) < 0.7)  # some empty sectors
    db = rng.random((5, 20, 60)) * (rng.random((5, 1, 60)) < 0.7)
    db[2] = np.roll(q[1], 17, axis=1)  # a rotated copy: distance 0
    got, _ = sc_distance_matrix(q, db)
    for i in range(4):
        for j in range(5):
            assert got[i, j] == pytest.approx(sc_distance(q[i], db[j])[0], abs=1e-9)
    assert got[1, 2] == pytest.approx(0.0, abs=1e-9)


def test_synthetic_protocol_split(town_root: Path) -> None:
    seqs = read_synthetic(town_root)
    assert [s.meta["session"] for s in seqs] == [0, 1, 2]
    assert seqs[0].sensor == NARROW
    assert [s.name for s in synthetic_splits(town_root)] == [f"synthetic:{q.name}" for q in seqs[1:]]
    splits = synthetic_splits(seqs)
    assert len(splits) == 2
    total = 0
    for split, q in zip(splits, seqs[1:]):
        assert split.database is seqs[0] and split.queries is q
        np.testing.assert_array_equal(split.db_idx, np.arange(len(seqs[0])))
        d = np.linalg.norm(q.positions[:, None, :2] - seqs[0].positions[None, :, :2], axis=-1)
        np.testing.assert_array_equal(split.q_idx, np.flatnonzero(d.min(axis=1) < 9.0))
        gt = ground_truth(split)
        assert gt.has_positive.all()
        for k, qi in enumerate(split.q_idx):
            np.testing.assert_array_equal(gt.positives[k], np.flatnonzero(d[qi] < 9.0))
            assert gt.nearest[k] == np.argmin(d[qi])
        total += len(split.q_idx)
        cats = query_categories(split, gt)
        assert set(cats) <= set(CATEGORIES)
    assert total >= 20


def test_a_folder_of_towns_gives_every_towns_splits(town_root: Path, tmp_path: Path) -> None:
    (tmp_path / "a").symlink_to(town_root, target_is_directory=True)
    (tmp_path / "b").symlink_to(town_root, target_is_directory=True)
    (tmp_path / "notes").mkdir()
    names = [s.name for s in synthetic_splits(tmp_path)]
    assert names == ["synthetic:a/session_1", "synthetic:a/session_2", "synthetic:b/session_1", "synthetic:b/session_2"]
    with pytest.raises(ValueError, match="no session_"):
        synthetic_splits(tmp_path / "notes")


def test_causal_protocol_database_is_older_than_the_gap() -> None:
    # A drive along x and back: frame i at x_i, returning over the same road.
    x = np.r_[np.arange(0, 100, 2.0), np.arange(100, 0, -2.0)]
    poses = np.tile(np.eye(4), (len(x), 1, 1))
    poses[:, 0, 3] = x
    seq = Sequence("line", SensorConfig.kitti(), poses, np.arange(len(x)) * 0.1, load=lambda i: None)
    split = causal_split(seq, gap_frames=30)
    np.testing.assert_array_equal(split.q_idx, np.arange(31, len(x)))
    allowed = allowed_database(split)
    gt = ground_truth(split)
    for k, q in enumerate(split.q_idx):
        np.testing.assert_array_equal(np.flatnonzero(allowed[k]), np.arange(q - 30))
        expect = [j for j in range(q - 30) if abs(x[j] - x[q]) < 9.0]
        np.testing.assert_array_equal(gt.positives[k], expect)
    # Early queries on the way out have no revisit yet; late ones on the way back do.
    assert not gt.has_positive[0] and gt.has_positive[-1]


def test_scan_context_evaluation_on_the_tiny_town(town_root: Path) -> None:
    splits = synthetic_splits(town_root)
    results = [evaluate_split(s, SplitRanker(ScanContextDescriptor()), k=20, categories=True) for s in splits]
    for s, r in zip(splits, results):
        gt = ground_truth(s)
        for k in range(len(r.q_idx)):
            np.testing.assert_array_equal(r.hits[k], np.isin(r.top_idx[k], gt.positives[k]))
        assert np.all(np.diff(r.top_dist, axis=1) >= 0)
    m = report(results, drop_without_positive=True)
    for key in REQUIRED:
        assert key in m
    assert 0.0 <= m["recall@1"] <= m["recall@5"] <= m["recall@10"] <= m["recall@20"] <= 1.0
    assert m["queries"] == sum(len(s.q_idx) for s in splits)
    assert sum(m[c]["queries"] for c in CATEGORIES) == m["queries"]
    assert m["recall@1"] > 0.3  # a working baseline on a clean town


def test_mptf_evaluate_writes_the_results_folder(town_root: Path, tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app
    from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript

    torch.manual_seed(0)
    model_path = export_torchscript(MPTFNet(ModelConfig.small(rows=NARROW.height, width=NARROW.width)).eval(), tmp_path / "m.pt", NARROW)
    runner = CliRunner()
    for name, extra in (("mptf", ["--model", str(model_path)]), ("sc", ["--descriptor", "scan_context"])):
        out = tmp_path / name
        res = runner.invoke(app, ["evaluate", "--dataset", "synthetic", "--root", str(town_root), "--out", str(out),
                                  "--no-progress", "--yaw", "90", "--descriptor-cache", str(tmp_path / "dc"), *extra])
        assert res.exit_code == 0, res.output
        m = json.loads((out / "metrics.json").read_text())
        for key in REQUIRED:
            assert key in m and 0.0 <= m[key] <= (1.0 if key != "queries" else 1e9)
        for c in CATEGORIES:
            assert c in m and "queries" in m[c]
        assert m["yaw_deg"] == 90.0
        cfg = json.loads((out / "config.json").read_text())
        assert cfg["yaw_deg"] == 90.0 and cfg["sensor"]["width"] == NARROW.width
        for plot in ("recall_at_n.png", "pr_curve.png", "trajectory_0.png"):
            assert (out / plot).stat().st_size > 0
    # The rotation study: Recall@1 at several query yaws, and its plot.
    out = tmp_path / "sweep"
    res = runner.invoke(app, ["evaluate", "--dataset", "synthetic", "--root", str(town_root), "--out", str(out), "--no-progress",
                              "--descriptor", "scan_context", "--yaw-sweep", "0,180"])
    assert res.exit_code == 0, res.output
    study = json.loads((out / "metrics.json").read_text())["yaw_study_recall@1"]
    assert set(study) == {"0", "180"} and all(0.0 <= v <= 1.0 for v in study.values())
    assert (out / "recall_vs_yaw.png").stat().st_size > 0
    # Neither or both of --model / --descriptor is refused.
    res = runner.invoke(app, ["evaluate", "--dataset", "synthetic", "--root", str(town_root), "--out", str(tmp_path / "x")])
    assert res.exit_code != 0


@pytest.mark.parametrize("exhaustive", [False, True])
def test_the_evaluation_ranks_what_the_node_queries(town_root: Path, exhaustive: bool) -> None:
    """One path from cloud to ranking: the evaluation's top-1 of every query is the match the
    node's recognizer (``top_k`` 20, as the evaluation ranks 20) returns for it against a map
    of the database frames (Scan Context: the ring-key prefilter and the quantised grids);
    ``exhaustive`` (the paper's protocol) drops the prefilter and agrees with it wherever the
    prefilter kept the best frame."""
    from mptf_ros.config import RecognizerConfig
    from mptf_ros.recognizer import PlaceRecognizer
    from mptf_ros.sensors.pointcloud import Cloud

    split = synthetic_splits(town_root)[0]
    descriptor = ScanContextDescriptor(SensorConfig.nuscenes())
    result = evaluate_split(split, SplitRanker(descriptor, exhaustive=exhaustive), k=20)
    cfg = RecognizerConfig(descriptor="scan_context", sensor="nuscenes", top_k=20, distance_threshold=2.5,
                           exclude_recent_s=0.0, exclude_recent_frames=0, verification={"icp": False})
    mapper = PlaceRecognizer.from_config(cfg)
    db_idx = np.asarray(split.db_idx)
    for i in db_idx:
        c = split.database[int(i)]
        assert mapper.describe(Cloud(c.xyz, c.intensity, c.stamp_ns)) is not None
    node = PlaceRecognizer(descriptor, mapper.database, mode="localization", top_k=20, distance_threshold=2.5)
    agree = 0
    for k, i in enumerate(split.q_idx):
        c = split.queries[int(i)]
        kf = node.describe(Cloud(c.xyz, c.intensity, c.stamp_ns))
        match = int(db_idx[kf.matches[0][0].keyframe_id])
        if exhaustive:
            agree += match == result.top_idx[k, 0]
        else:
            assert match == result.top_idx[k, 0], k
            assert kf.matches[0][1] == pytest.approx(result.top_dist[k, 0], abs=1e-9)
    if exhaustive:
        assert agree >= 0.8 * len(split.q_idx)
