"""``mptf bench relocalise``: how long a robot started anywhere drives before it knows where it
is in a saved map.

The drive is localised once, cloud by cloud, through the same core the node runs
(``mode: localization`` with its defaults, every cloud a keyframe): in that mode a query
depends only on its own cloud and the map (no exclusion window, no state carried from one
cloud to the next), so starting the drive at cloud ``i`` gives from ``i`` on exactly what the
whole drive gives. For each of ``starts`` random start clouds the first fix is the first cloud
from there with a verified map pose: the seconds and metres driven to it (metres along the
ground truth) and, with the map's own bag (``map_bag``), the error of that pose against the
ground truth (the map frame laid onto the ground truth's by the map keyframes).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.config import RecognizerConfig
from mptf_ros.datasets.rosbag import BagClouds

__all__ = ["run_relocalise_bench"]


def run_relocalise_bench(map_path: str | Path, bag: str | Path, cfg: RecognizerConfig, starts: int = 20, seed: int = 0,
                         map_bag: str | Path | None = None, out: Path | None = None, progress: bool = True,
                         echo: Callable[[str], Any] = print) -> dict[str, Any]:
    """Localise ``bag`` in the map at ``map_path``; the first fix from ``starts`` random starts."""
    from mptf_ros.database import DescriptorDatabase
    from mptf_ros.evaluation.trajectory_error import rigid_alignment
    from mptf_ros.map_pose import best_map_pose
    from mptf_ros.poses import invert, pose_from_xyzrpy, wrap_angle, yaw_of
    from mptf_ros.recognizer import PlaceRecognizer

    if cfg.mode != "localization":
        raise ValueError("mptf bench relocalise localises: the config's mode must be localization")
    cfg = cfg.replace(database_path=str(map_path), keyframe_every_n=1, keyframe_distance=0.0)
    source = BagClouds(bag, intensity_field=cfg.intensity_field or None)
    clouds = [(c, gt) for c, _, gt in source]
    if len(clouds) < 2:
        raise ValueError(f"{bag} has fewer than two clouds")
    lidar_to_base = pose_from_xyzrpy(cfg.lidar_to_base)
    rec = PlaceRecognizer.from_config(cfg)
    fixes: list[np.ndarray | None] = []
    iterator: Any = clouds
    if progress:
        from tqdm import tqdm

        iterator = tqdm(clouds, unit="cloud", desc="localise", dynamic_ncols=True)
    try:
        for cloud, _ in iterator:
            keyframe = rec.describe(cloud)
            found = None
            if keyframe is not None:
                found = best_map_pose(keyframe, rec.verify(keyframe), lidar_to_base)
            fixes.append(None if found is None else found.pose)
    finally:
        rec.close()
    stamps = np.array([c.stamp_s for c, _ in clouds])
    gts = [gt for _, gt in clouds]
    have_gt = all(g is not None for g in gts)
    along = np.zeros(len(clouds))
    if have_gt:
        steps = [float(np.linalg.norm(gts[i + 1][:3, 3] - gts[i][:3, 3])) for i in range(len(clouds) - 1)]
        along[1:] = np.cumsum(steps)
    align = None
    if map_bag is not None and have_gt:
        db = DescriptorDatabase.load(map_path)
        map_gt = BagClouds(map_bag).gt
        rows = [(db.pose(int(k)), map_gt.lookup(db.stamp(int(k)))) for k in db.keyframe_ids]
        rows = [(m, g) for m, g in rows if m is not None and g is not None]
        if len(rows) >= 3:
            align = rigid_alignment(np.stack([m[:3, 3] for m, _ in rows]), np.stack([g[:3, 3] for _, g in rows]))
    rng = np.random.default_rng(seed)
    chosen = sorted(rng.choice(len(clouds) - 1, size=min(starts, len(clouds) - 1), replace=False).tolist())
    rows_out = []
    for i in chosen:
        j = next((k for k in range(i, len(clouds)) if fixes[k] is not None), None)
        row: dict[str, Any] = {"start": i, "start_stamp": float(stamps[i])}
        if j is None:
            row.update(fixed=False)
        else:
            row.update(fixed=True, seconds=float(stamps[j] - stamps[i]), metres=float(along[j] - along[i]) if have_gt else None)
            if align is not None:
                est = align @ fixes[j]
                base_gt = gts[j] @ invert(lidar_to_base)
                row["error_m"] = float(np.linalg.norm(est[:3, 3] - base_gt[:3, 3]))
                row["yaw_error_deg"] = abs(math.degrees(wrap_angle(yaw_of(est) - yaw_of(base_gt))))
        rows_out.append(row)
    fixed = [r for r in rows_out if r["fixed"]]

    def med(key: str) -> float | None:
        vals = [r[key] for r in fixed if r.get(key) is not None]
        return float(np.median(vals)) if vals else None

    summary = {
        "map": str(map_path), "bag": str(bag), "starts": len(rows_out), "fixed": len(fixed),
        "clouds_with_a_fix": sum(f is not None for f in fixes), "clouds": len(clouds),
        "seconds_to_first_fix_median": med("seconds"), "metres_to_first_fix_median": med("metres"),
        "seconds_to_first_fix_max": max((r["seconds"] for r in fixed), default=None),
        "first_fix_error_median_m": med("error_m"), "first_fix_yaw_error_median_deg": med("yaw_error_deg"),
        "first_fix_error_max_m": max((r["error_m"] for r in fixed if "error_m" in r), default=None),
        "per_start": rows_out,
    }
    echo(f"{'start':>6} {'stamp s':>12} {'seconds':>8} {'metres':>8} {'error m':>8} {'yaw deg':>8}")
    for r in rows_out:
        if not r["fixed"]:
            echo(f"{r['start']:>6} {r['start_stamp']:>12.1f} {'no fix':>8}")
            continue
        fmt = lambda v: "-" if v is None else f"{v:8.2f}"  # noqa: E731
        echo(f"{r['start']:>6} {r['start_stamp']:>12.1f} {r['seconds']:8.2f} {fmt(r['metres'])} {fmt(r.get('error_m'))} "
             f"{fmt(r.get('yaw_error_deg'))}")
    r = lambda v, d=2: "n/a" if v is None else f"{v:.{d}f}"  # noqa: E731
    metres = [x["metres"] for x in fixed if x.get("metres") is not None]
    echo(f"first fix from {len(rows_out)} random starts: {len(fixed)} fixed; median {r(summary['seconds_to_first_fix_median'])} s "
         f"and {r(summary['metres_to_first_fix_median'])} m of driving (at most {r(summary['seconds_to_first_fix_max'])} s, "
         f"{r(max(metres) if metres else None)} m); error median {r(summary['first_fix_error_median_m'], 3)} m, at most "
         f"{r(summary['first_fix_error_max_m'], 3)} m ({summary['clouds_with_a_fix']} of {len(clouds)} clouds have a verified map pose)")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "relocalise.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
