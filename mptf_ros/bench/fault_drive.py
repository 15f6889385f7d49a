"""Copy a drive's bag with every n-th cloud replaced by a degenerate one (a fault drive).

The replaced clouds cycle through the faults the cloud gate must stop: 5,000 returns within
1-1.5 m of the sensor (a covered or blocked LiDAR), 5,000 points at the origin, 5,000 points
beyond the range. Every other message is copied as it is, so ``mptf replay`` of the copy and
of the original can be compared (README, "Failure behaviour").

    mptf bench fault-drive /tmp/town/session_0 /tmp/town_faults --every 25
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

__all__ = ["write_fault_drive", "degenerate_xyz"]


def degenerate_xyz(kind: int, n: int, rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    if kind == 0:
        return (d * rng.uniform(1.0, 1.5, (n, 1))).astype(np.float32)
    if kind == 1:
        return np.zeros((n, 3), np.float32)
    return (d * rng.uniform(81.0, 200.0, (n, 1))).astype(np.float32)


def write_fault_drive(src: Path, dst: Path, every: int, topic: str = "/points", seed: int = 0) -> int:
    """Copy ``src`` to ``dst`` with every ``every``-th cloud of ``topic`` replaced; returns how
    many were replaced."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(seed)
    store = get_typestore(Stores.ROS2_JAZZY)
    if dst.exists():
        shutil.rmtree(dst)
    replaced = 0
    with AnyReader([src]) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        k = 0
        for conn, stamp, raw in reader.messages():
            if conn.topic == topic:
                k += 1
                if k % every == 0:
                    msg = reader.deserialize(raw, conn.msgtype)
                    xyz = degenerate_xyz(replaced % 3, 5000, rng)
                    buf = np.zeros((len(xyz), 4), "<f4")
                    buf[:, :3] = xyz
                    F = store.types["sensor_msgs/msg/PointField"]
                    fields = [F(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(["x", "y", "z", "intensity"])]
                    out = store.types["sensor_msgs/msg/PointCloud2"](
                        header=msg.header, height=1, width=len(xyz), fields=fields, is_bigendian=False, point_step=16,
                        row_step=16 * len(xyz), data=buf.reshape(-1).view(np.uint8), is_dense=True)
                    raw = store.serialize_cdr(out, conn.msgtype)
                    replaced += 1
            writer.write(conns[conn.id], stamp, raw)
    return replaced
