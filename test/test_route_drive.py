"""The in-session loop-closure protocol (``mptf evaluate --route-drive``): the grading function
against a brute-force reading of its definition, and a tiny drive through the recognizer."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.evaluation.route_drive import (
    HEADING_CATEGORIES,
    evaluate_route_drive,
    grade_closures,
    heading_category,
    open_route_drive,
    past_revisits,
    read_closures_csv,
    write_closures_csv,
)
from mptf_ros.world import revisit_pairs


def _pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    a = math.radians(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:2, 3] = x, y
    return T


def _drive() -> tuple[np.ndarray, np.ndarray]:
    """One frame a second: east along y=0, back west a lane (2 m) beside it, north across the
    street at x=20, east along y=0 again."""
    poses = [_pose(x, 0, 0) for x in range(40)] + [_pose(39 - k, 2, 180) for k in range(40)]
    poses += [_pose(20, y, 90) for y in range(-20, 20)] + [_pose(x, 0, 0) for x in range(40)]
    return np.stack(poses), np.arange(160, dtype=np.float64)


def _brute_force(poses: np.ndarray, stamps: np.ndarray, closures: list[tuple[int, int]], radius: float,
                 gap: float) -> dict:
    """The protocol's definitions read literally, one frame at a time."""
    xy = poses[:, :2, 3]
    seen: set[int] = set()
    kept = []
    for q, m in closures:
        if q in seen:
            continue
        seen.add(q)
        if stamps[q] - stamps[m] >= gap:
            kept.append((q, m))
    true = [np.linalg.norm(xy[q] - xy[m]) <= radius for q, m in kept]
    found = {q for (q, _), t in zip(kept, true) if t}
    cats: dict[str, list[bool]] = {c: [] for c in HEADING_CATEGORIES}
    revisits = 0
    for i in range(len(xy)):
        older = [j for j in range(i) if stamps[i] - stamps[j] >= gap and np.linalg.norm(xy[i] - xy[j]) <= radius]
        if not older:
            continue
        revisits += 1
        j = min(older, key=lambda j: (np.linalg.norm(xy[i] - xy[j]), j))
        d = abs((math.degrees(math.atan2(poses[i][1, 0], poses[i][0, 0]) - math.atan2(poses[j][1, 0], poses[j][0, 0]))
                 + 180) % 360 - 180)
        cats["same_heading" if d < 45 else "opposite_heading" if d > 135 else "crossing_heading"].append(i in found)
    return {"precision": sum(true) / len(kept), "recall": len(found) / revisits, "revisit_frames": revisits,
            "true_closures": sum(true), "categories": {c: (len(v), sum(v)) for c, v in cats.items()}}


def test_grade_closures_reads_the_protocol_literally() -> None:
    poses, stamps = _drive()
    closures = [(120 + k, k) for k in range(20)]  # the second pass east: same heading, on the spot
    closures += [(60 + k, 39 - 20 - k) for k in range(10)]  # back west: opposite heading, 2 m aside
    closures += [(150, 5), (100, 85), (121, 0)]  # 25 m off (false); 15 s old (too recent); a second one
    grade = grade_closures(poses, stamps, closures)
    assert grade["closures"] == 31 and grade["closures_too_recent"] == 1 and grade["frames"] == 160
    for radius in (9.0, 5.0):
        block, ref = grade[f"{radius:g}m"], _brute_force(poses, stamps, closures, radius, 30.0)
        assert block["precision"] == pytest.approx(ref["precision"]) and block["recall"] == pytest.approx(ref["recall"])
        assert (block["revisit_frames"], block["true_closures"]) == (ref["revisit_frames"], ref["true_closures"])
        for c in HEADING_CATEGORIES:
            got = block["categories"][c]
            assert (got["revisit_frames"], got["found"]) == ref["categories"][c], (radius, c)
        assert all(block["categories"][c]["revisit_frames"] > 0 for c in HEADING_CATEGORIES)
    assert grade["9m"]["precision"] == pytest.approx(30 / 31) and grade["9m"]["false_closure_error_median_m"] == 25.0
    assert grade_closures(poses, stamps, [])["9m"]["precision"] is None
    with pytest.raises(ValueError, match="0..159"):
        grade_closures(poses, stamps, [(160, 0)])


def test_revisits_are_the_worlds_revisit_queries() -> None:
    poses, stamps = _drive()
    for radius, gap in ((9.0, 30.0), (5.0, 30.0), (9.0, 60.0)):
        nearest = past_revisits(poses, stamps, radius, gap)
        pairs = revisit_pairs(poses, radius, gap, stamps)
        np.testing.assert_array_equal(np.flatnonzero(nearest >= 0), pairs[:, 0])
        xy = poses[:, :2, 3]  # the same nearest distance (ties may pick another frame)
        np.testing.assert_allclose(np.linalg.norm(xy[pairs[:, 0]] - xy[nearest[pairs[:, 0]]], axis=1),
                                   np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1))


def test_heading_categories() -> None:
    origin = _pose(0, 0, 10)
    for yaw, cat in ((10 + 44, "same_heading"), (10 - 46, "crossing_heading"), (10 + 134, "crossing_heading"),
                     (10 + 136, "opposite_heading"), (10 - 170, "opposite_heading"), (370, "same_heading")):
        assert heading_category(origin, _pose(5, 5, yaw)) == cat, yaw


def test_closures_csv_round_trip(tmp_path: Path) -> None:
    c = np.array([[40, 3], [41, 4]])
    np.testing.assert_array_equal(read_closures_csv(write_closures_csv(tmp_path / "c.csv", c, np.arange(50.0))), c)
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="query_frame and match_frame"):
        read_closures_csv(tmp_path / "bad.csv")


def _rounded(v: object) -> object:
    """Floats to 6 decimals, recursively (KITTI poses.txt holds 10 digits)."""
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    return round(v, 6) if isinstance(v, float) else v


@pytest.fixture(scope="module")
def tiny_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short loop drive (every 15th scan, 80 s) with revisits beyond 30 s, in both formats."""
    from mptf_ros.world import Town, simulate_drive, write_kitti, write_rosbag

    root = tmp_path_factory.mktemp("route_drive")
    frames = simulate_drive(Town.generate(11), "nuscenes", frames=110, stride=15)
    write_kitti(root / "kitti", frames, "nuscenes")
    write_rosbag(root / "bag", frames, "nuscenes")
    return root


def test_a_drive_through_the_recognizer_is_graded_alike_from_both_formats(tiny_drive: Path) -> None:
    from mptf_ros.config import load_config

    # every top-1 accepted (threshold 1, no registration): each keyframe's closure is its top-1
    cfg = load_config(None, descriptor="scan_context", distance_threshold=1.0, verification={"icp": False})
    a, b = (evaluate_route_drive(open_route_drive(tiny_drive / fmt), cfg) for fmt in ("kitti", "bag"))
    np.testing.assert_array_equal(a.closures, b.closures)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-6)
    assert _rounded(a.grade) == _rounded(b.grade) and a.stats["keyframes"] == 110 and a.grade["9m"]["revisit_frames"] >= 10
    # a closure for every frame with a database entry outside the recognizer's exclusion
    # (30 s and the 50 newest keyframes), each matched to a frame at least 30 s older
    s = a.stamps_s
    eligible = [k for k in range(len(s)) if np.any(s[: max(0, k - 50)] <= s[k] - 30.0)]
    np.testing.assert_array_equal(a.closures[:, 0], eligible)
    assert np.all(s[a.closures[:, 0]] - s[a.closures[:, 1]] >= 30.0) and a.grade["closures_too_recent"] == 0
    assert a.grade["9m"]["true_closures"] + a.grade["9m"]["false_closures"] == len(eligible)
    with pytest.raises(ValueError, match="mode must be mapping"):
        evaluate_route_drive(open_route_drive(tiny_drive / "kitti"), cfg.replace(mode="localization"))


def test_mptf_evaluate_route_drive_command(tiny_drive: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app

    runner = CliRunner()
    out = tmp_path / "sc"
    res = runner.invoke(app, ["evaluate", "--route-drive", str(tiny_drive / "kitti"), "--descriptor", "scan_context",
                              "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "at 9m: precision" in res.output and "same / opposite / crossing heading" in res.output
    result = json.loads((out / "route_drive.json").read_text())
    assert result["system"] == "scan_context" and {"9m", "5m"} <= set(result)
    assert "sensor: nuscenes" in (out / "config.yaml").read_text()
    # another system's closures (here the same ones, read back) get the same grade
    again = tmp_path / "again"
    res = runner.invoke(app, ["evaluate", "--route-drive", str(tiny_drive / "bag"), "--closures", str(out / "closures.csv"),
                              "--out", str(again)])
    assert res.exit_code == 0, res.output
    assert _rounded(json.loads((again / "route_drive.json").read_text())["9m"]) == _rounded(result["9m"])
    bad = runner.invoke(app, ["evaluate", "--route-drive", str(tmp_path / "missing"), "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "not found" in bad.output
