"""``mptf bench kills``: a mapping node killed at random instants, and the map it leaves.

Each trial starts the installed ``place_recognizer`` on a fresh map file (saves every
``save_every`` keyframes), plays a drive to it over DDS at ``rate`` times the bag's pace,
and at a random instant sends one of six stops: SIGKILL, SIGINT or SIGTERM, to the node alone
or to its whole process group (a terminal's Ctrl-C, systemd's stop). Then it checks what is on
disk: the map loads, every keyframe in it has its cloud (the store the map file names), and
localising the next session in it (the same core in this process, ``mode: localization``
with its defaults) gives verified top-1 poses, graded against both bags' ground truth. The
counts per kind of stop are printed and written to ``kills.json``.

Run it where DDS stays on the machine, as the tests do:
``unshare -rn sh -c 'ip link set lo up && ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST mptf bench kills ...'``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.bench.live import _node_args
from mptf_ros.config import RecognizerConfig
from mptf_ros.datasets.rosbag import BagClouds

__all__ = ["run_kill_bench", "STOPS"]

#: (signal, to the whole group?) of each kind of stop.
STOPS: dict[str, tuple[int, bool]] = {
    "SIGKILL node": (signal.SIGKILL, False), "SIGKILL group": (signal.SIGKILL, True),
    "SIGINT node": (signal.SIGINT, False), "SIGINT group": (signal.SIGINT, True),
    "SIGTERM node": (signal.SIGTERM, False), "SIGTERM group": (signal.SIGTERM, True),
}


def _check_map(path: Path) -> tuple[str, Any]:
    """``("none", None)`` before the first save, ``("whole", db)``, or ``("broken", reason)``."""
    from mptf_ros.database import DatabaseError, DescriptorDatabase
    from mptf_ros.verification.cloud_store import MapClouds, MapError

    if not path.exists():
        return "none", None
    try:
        db = DescriptorDatabase.load(path)
        clouds = MapClouds.open(path, db.map_id, db.clouds)
    except (DatabaseError, MapError, OSError) as err:
        return "broken", str(err)
    missing = sorted(set(int(k) for k in db.keyframe_ids) - set(clouds.entries))
    if missing:
        return "broken", f"{len(missing)} keyframes without their cloud"
    for key in clouds.entries:
        try:
            clouds.get(key)
        except OSError as err:
            return "broken", str(err)
    return "whole", db


def _localise(cfg: RecognizerConfig, path: Path, queries: list, map_gt: Any, radius: float) -> dict[str, int]:
    """Top-1 verified poses of ``queries`` in the map at ``path``: true / false matches (the
    map keyframe within ``radius`` of the query's truth) and unverified ones published."""
    from mptf_ros.config import config_from_dict
    from mptf_ros.recognizer import PlaceRecognizer

    loc = config_from_dict({"mode": "localization", "database_path": str(path), "descriptor": cfg.descriptor,
                            "model_path": cfg.model_path, "sensor": cfg.sensor, "device": cfg.device})  # its own defaults
    rec = PlaceRecognizer.from_config(loc)
    out = Counter()
    try:
        for cloud, gt in queries:
            cands = rec.process(cloud)
            if not cands:
                continue
            c = cands[0]
            if not np.isfinite(c.fitness):
                out["unverified_published"] += 1
                continue
            match = map_gt.lookup(float(c.match_stamp))
            ok = match is not None and float(np.linalg.norm(match[:3, 3] - gt[:3, 3])) <= radius
            out["true" if ok else "false"] += 1
    finally:
        rec.close()
    return dict(out)


def run_kill_bench(map_bag: str | Path, next_bag: str | Path, cfg: RecognizerConfig, kills: int = 200, seed: int = 0,
                   rate: float = 4.0, save_every: int = 10, queries: int = 20, radius: float = 9.0,
                   out: Path | None = None, echo: Callable[[str], Any] = print) -> dict[str, Any]:
    """``kills`` trials (see the module docstring); returns and writes the summary."""
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from mptf_ros.ros.conversions import cloud_to_msg

    work = Path(out) if out is not None else Path("kills_out")
    work.mkdir(parents=True, exist_ok=True)
    drive = [(c, gt) for c, _, gt in BagClouds(map_bag, intensity_field=cfg.intensity_field or None)]
    nxt = BagClouds(next_bag, intensity_field=cfg.intensity_field or None)
    later = [(c, gt) for c, _, gt in nxt]
    if not drive or not later or any(gt is None for _, gt in drive + later):
        raise ValueError("both bags need clouds with ground truth (/ground_truth)")
    map_gt = BagClouds(map_bag).gt
    pick = np.linspace(0, len(later) - 1, min(queries, len(later))).round().astype(int)
    query_set = [later[i] for i in pick]
    msgs = [cloud_to_msg(c.xyz, c.intensity, c.stamp_ns) for c, _ in drive]
    span = (drive[-1][0].stamp_s - drive[0][0].stamp_s) / rate
    rng = np.random.default_rng(seed)
    path = work / "map.mptfdb"
    rows: list[dict[str, Any]] = []
    rclpy.init()
    node = rclpy.create_node("mptf_kill_bench")
    pub = node.create_publisher(PointCloud2, cfg.cloud_topic, qos_profile_sensor_data)
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")}
    trial_cfg = cfg.replace(database_path=str(path), save_every_n_keyframes=save_every, odom_topic="")
    try:
        for trial in range(kills):
            for stale in (path, path.with_name(path.name + ".clouds")):
                shutil.rmtree(stale, ignore_errors=True) if stale.is_dir() else stale.unlink(missing_ok=True)
            kind = str(rng.choice(list(STOPS)))
            sig, group = STOPS[kind]
            at = float(rng.uniform(0.5, span))
            proc = subprocess.Popen(_node_args(trial_cfg), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    env=env, start_new_session=True)
            lines: list[str] = []
            reader = threading.Thread(target=lambda p=proc, out=lines: out.extend(p.stdout), daemon=True)
            reader.start()
            # The node says it listens once it is built (a killed node's subscription may
            # still be known to DDS for a while, so the subscription count alone is not enough).
            deadline = time.monotonic() + 120
            while (not any("listening on" in ln for ln in lines) or pub.get_subscription_count() == 0) \
                    and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            t0, s0, sent = time.monotonic(), drive[0][0].stamp_s, 0
            for (cloud, _), msg in zip(drive, msgs):
                due = t0 + (cloud.stamp_s - s0) / rate
                if due - t0 > at:
                    break
                time.sleep(max(0.0, due - time.monotonic()))
                pub.publish(msg)
                sent += 1
            time.sleep(max(0.0, t0 + at - time.monotonic()))
            if proc.poll() is None:
                (os.killpg if group else os.kill)(proc.pid, sig)
            try:
                proc.wait(timeout=120)
                hung = False
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                hung = True
            reader.join(5.0)
            log = "".join(lines)
            state, db = _check_map(path)
            row: dict[str, Any] = {"trial": trial, "stop": kind, "at_s": round(at, 2), "clouds_sent": sent,
                                   "exit": proc.returncode, "hung": hung, "map": state}
            if state == "broken":
                row["reason"] = db
            elif state == "whole":
                row["keyframes"] = len(db)
                row["localisation"] = _localise(cfg, path, query_set, map_gt, radius) if len(db) >= 5 else None
            if sig != signal.SIGKILL and not group and state != "whole" and sent >= save_every:
                row["note"] = log[-400:]
            rows.append(row)
            loc = row.get("localisation") or {}
            echo(f"trial {trial:3d} {kind:14s} at {at:5.1f} s: exit {proc.returncode}, map {state}"
                 + (f" ({row['keyframes']} keyframes; localised {loc.get('true', 0)} true, {loc.get('false', 0)} false)"
                    if state == "whole" else f" ({row.get('reason', '')})" if state == "broken" else ""))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    summary = _summary(rows)
    (work / "kills.json").write_text(json.dumps({"summary": summary, "trials": rows}, indent=2) + "\n")
    for kind, s in summary["by_stop"].items():
        echo(f"{kind:14s} {s['trials']:3d} trials: {s['whole']} whole maps, {s['none']} before the first save, "
             f"{s['broken']} broken; exit status 0: {s['exit_0']}")
    t = summary["localisation"]
    echo(f"in all: {summary['whole']} whole, {summary['none']} before the first save, {summary['broken']} broken, "
         f"{summary['hung']} hung; localising the next session: {t['true']} true, {t['false']} false top-1 verified "
         f"poses (precision {t['precision']}), {t['unverified_published']} unverified published")
    return summary


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    by: dict[str, dict[str, int]] = {}
    loc = Counter()
    for r in rows:
        s = by.setdefault(r["stop"], Counter())
        s["trials"] += 1
        s[r["map"]] += 1
        s["exit_0"] += r["exit"] == 0
        loc.update(r.get("localisation") or {})
    total = {k: sum(s.get(k, 0) for s in by.values()) for k in ("whole", "none", "broken")}
    tp, fp = loc.get("true", 0), loc.get("false", 0)
    return {
        "trials": len(rows), **total, "hung": sum(r["hung"] for r in rows),
        "by_stop": {k: {"trials": v["trials"], "whole": v["whole"], "none": v["none"], "broken": v["broken"],
                        "exit_0": v["exit_0"]} for k, v in sorted(by.items())},
        "localisation": {"true": tp, "false": fp, "unverified_published": loc.get("unverified_published", 0),
                         "precision": round(tp / (tp + fp), 4) if tp + fp else None},
    }
