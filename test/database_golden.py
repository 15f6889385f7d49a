"""Deterministic small databases and the golden files that the code before the package split
wrote for them (test/data/database_v1_<kind>.mptfdb), for the byte-compatibility tests.

They were written by commit 81d0a65 (``mptf_ros/database.py``, one module), FAISS 1.16.1.
Regenerate them only with that code first on the path (they must stay what it wrote)::

    mkdir /tmp/db-old && git archive 81d0a65 | tar -x -C /tmp/db-old
    PYTHONPATH=/tmp/db-old .venv/bin/python test/database_golden.py   # says which code it ran

``build`` uses only arguments both versions accept (the descriptor's name positionally).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

KINDS = ("flat", "ivf", "hnsw")
DATA = Path(__file__).resolve().parent / "data"
MODEL_SHA256 = "c0ffee" * 10 + "abcd"


def golden_path(kind: str) -> Path:
    return DATA / f"database_v1_{kind}.mptfdb"


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = rng.uniform(-50, 50, (n, 3))
    c, s = np.cos(np.arange(n) * 0.1), np.sin(np.arange(n) * 0.1)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    return poses


def build(database_class: Any, kind: str) -> Any:
    """A small database of ``kind`` with every column in use somewhere: poses and signatures
    for some rows only, an own keyframe id, an older stamp (a second session's clock)."""
    rng = np.random.default_rng(20261214)
    dim = 8
    if kind == "flat":
        db = database_class(dim, "flat", 12.5, 3, MODEL_SHA256, "scan_context", "kitti")
        n = 40
        x = rng.standard_normal((n, dim)).astype(np.float32)
        stamps = 100.0 + 0.5 * np.arange(n)
        poses = _poses(rng, n)
        sigs = rng.integers(0, 256, (n, 6), dtype=np.uint8)
        db.add_batch(x[:30], stamps[:30], poses=poses[:30], signatures=sigs[:30])
        db.add(x[30], 90.0, keyframe_id=500)  # older stamp, own id, no pose, no signature
        for i in range(31, n):
            db.add(x[i], stamps[i], pose=poses[i] if i % 2 else None, signature=sigs[i] if i % 3 else None)
        return db
    if kind == "hnsw":
        db = database_class(dim, "hnsw", 0.0, 0, MODEL_SHA256, "mptf", "nuscenes", None, 32, 4, 16)
        n = 40
        x = rng.standard_normal((n, dim)).astype(np.float32)
        db.add_batch(x, np.arange(n, dtype=np.float64), signatures=rng.integers(0, 256, (n, 4), dtype=np.uint8))
        return db
    db = database_class(dim, "ivf", 30.0, 50, MODEL_SHA256, "mptf", "nclt", 2, 1)
    n = 100
    x = rng.standard_normal((n, dim)).astype(np.float32)
    db.add_batch(x[:70], np.arange(70, dtype=np.float64))
    for i in range(70, n):  # trains itself at 80 entries (40 per list)
        db.add(x[i], float(i))
    assert db.trained
    return db


def main() -> None:
    import mptf_ros.database
    from mptf_ros.database import DescriptorDatabase

    print(f"writing with {mptf_ros.database.__file__}")
    DATA.mkdir(exist_ok=True)
    for kind in KINDS:
        path = golden_path(kind)
        build(DescriptorDatabase, kind).save(path, overwrite=True)
        print(f"wrote {path} ({path.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
