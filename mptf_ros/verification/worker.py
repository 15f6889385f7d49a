"""GICP verification in a worker process, for the live node.

small_gicp holds the GIL while it registers, and preparing a cloud (covariances, KD-trees)
holds it much of the time too. In the node, verification shares the process with the
executor that receives the clouds and with the describe thread, and on two cores that
contention alone drops clouds (measured: 7 % of a drive at 10 Hz with verification in a
thread, 0.3 % without verification). :class:`VerifierProcess` runs a
:class:`~mptf_ros.verification.Verifier` in a process of its own and offers the part of its
interface the recognizer uses; the calling thread waits on a pipe, without the GIL.

The worker owns the keyframe clouds (its spill folder is its own, reclaimed like any other
when the process is gone). It ends when the node closes it or when its pipe closes (the node
died); when the worker dies, every later call raises ``VerificationError``, so candidates go
out unverified (counted) rather than being lost silently.

The worker is started with ``spawn`` (never ``fork`` in a process with DDS threads), so a
script that builds one must keep its top-level code under ``if __name__ == "__main__":``, as
``multiprocessing`` asks; the node, ``mptf`` and pytest do.
"""

from __future__ import annotations

import multiprocessing
import threading
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.verification.verifier import VerificationError, VerificationResult, Verifier

__all__ = ["VerifierProcess"]

#: Seconds the worker may take to start (imports, the spill folder).
START_TIMEOUT_S = 120.0


def _serve(conn: Any, kwargs: dict[str, Any]) -> None:
    """The worker: build the verifier, then answer ``(method, args)`` requests in order."""
    try:
        verifier = Verifier(**kwargs)
    except Exception as err:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", err))
        return
    conn.send(("ready", verifier.voxel_size))
    try:
        while True:
            try:
                method, args = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                return
            if method == "close":
                conn.send(("ok", None))
                return
            try:
                conn.send(("ok", getattr(verifier, method)(*args)))
            except Exception as err:  # noqa: BLE001 - the caller gets the exception
                conn.send(("error", err))
    finally:
        verifier.close()


class VerifierProcess:
    """A :class:`~mptf_ros.verification.Verifier` in a worker process (same arguments).

    Thread-safe: one request at a time goes through the pipe.
    """

    def __init__(self, **kwargs: Any) -> None:
        ctx = multiprocessing.get_context("spawn")  # never fork a process with DDS threads
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child, kwargs), name="mptf_verifier", daemon=True)
        self._lock = threading.Lock()
        self._closed = False
        self._process.start()
        child.close()
        if not self._conn.poll(START_TIMEOUT_S):
            self._process.kill()
            raise VerificationError(f"the verification worker did not start in {START_TIMEOUT_S:.0f} s")
        kind, value = self._receive()
        if kind == "error":
            self._process.join(5.0)
            raise value
        self.voxel_size = float(value)

    @classmethod
    def from_config(cls, cfg: Any, sensor: Any) -> VerifierProcess:
        return cls(**Verifier.config_kwargs(cfg, sensor))

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def _gone(self) -> VerificationError:
        self._process.join(1.0)
        return VerificationError(
            f"the verification worker (pid {self._process.pid}) is gone, exit code {self._process.exitcode}")

    def _receive(self) -> tuple[str, Any]:
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            raise self._gone() from None

    def _call(self, method: str, *args: Any) -> Any:
        with self._lock:
            if self._closed:
                raise VerificationError("the verification worker is closed")
            try:
                self._conn.send((method, args))
            except OSError:  # BrokenPipeError among them
                raise self._gone() from None
            kind, value = self._receive()
        if kind == "error":
            raise value
        return value

    # -- the Verifier interface the recognizer uses -----------------------------------------

    def check_keyframe(
        self, keyframe_id: int | None, xyz: np.ndarray, matches: list[tuple[int, float]]
    ) -> list[VerificationResult | VerificationError | None]:
        return self._call("check_keyframe", keyframe_id, np.ascontiguousarray(xyz, dtype=np.float32), matches)

    def store_cloud(self, keyframe_id: int, xyz: np.ndarray) -> None:
        self._call("store_cloud", keyframe_id, np.ascontiguousarray(xyz, dtype=np.float32))

    def open_archive(self, map_path: str | Path) -> None:
        self._call("open_archive", str(map_path))

    def save_map(self, map_path: str | Path) -> None:
        self._call("save_map", str(map_path))

    def stats(self) -> dict[str, int]:
        return self._call("stats")

    def __len__(self) -> int:
        return int(self.stats()["clouds_stored"])

    def close(self) -> None:
        """Stop the worker (it removes its spill folder); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._conn.send(("close", ()))
                if self._conn.poll(10.0):
                    self._conn.recv()
            except (EOFError, OSError):
                pass
            self._process.join(10.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(5.0)
            self._conn.close()
