"""GICP verification in a worker process, for the live node.

small_gicp holds the GIL while it registers, and preparing a cloud (covariances, KD-trees)
holds it much of the time too. In the node, verification shares the process with the
executor that receives the clouds and with the describe thread, and on two cores that
contention alone drops clouds (measured: 7 % of a drive at 10 Hz with verification in a
thread, 0.3 % without verification). :class:`VerifierProcess` runs a
:class:`~mptf_ros.verification.Verifier` in a process of its own and offers the part of its
interface the recognizer uses; the calling thread waits on a pipe, without the GIL.

What keeps a map whole whatever happens to the worker:

- The worker ignores SIGINT and SIGTERM (Ctrl-C signals the whole process group, systemd
  SIGTERMs it): it is stopped by its parent through the pipe, and it ends when the pipe
  closes (the parent died).
- Every keyframe cloud the worker stores is written at once into a *journal* folder that the
  parent owns and keeps locked (:class:`~mptf_ros.verification.cloud_store.KeyframeCloudStore`
  with ``journal``). A worker that dies (killed, out of memory) is started again on the same
  journal, at most :data:`MAX_RESTARTS` times, and finds every cloud again; the call it died
  in is tried once more. Only when the restarts are spent do later calls raise
  ``VerificationError`` (candidates go out unverified, counted).
- Saving the map's clouds reads the journal in this process (:meth:`VerifierProcess.save_map`),
  so a save works whether or not the worker lives.

The worker is started with ``spawn`` (never ``fork`` in a process with DDS threads), so a
script that builds one must keep its top-level code under ``if __name__ == "__main__":``, as
``multiprocessing`` asks; the node, ``mptf`` and pytest do.
"""

from __future__ import annotations

import multiprocessing
import shutil
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.verification.cloud_store import CloudStoreError, MapClouds, default_cache_root, make_locked_folder
from mptf_ros.verification.registration import VerificationError, VerificationResult
from mptf_ros.verification.verifier import Verifier

__all__ = ["VerifierProcess", "MAX_RESTARTS"]

#: Seconds the worker may take to start (imports, the spill folder).
START_TIMEOUT_S = 120.0
#: Times a dead worker is started again before verification gives up for the run.
MAX_RESTARTS = 3
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _serve(conn: Any, kwargs: dict[str, Any]) -> None:
    """The worker: build the verifier, then answer ``(method, args)`` requests in order."""
    for sig in _STOP_SIGNALS:  # the parent stops us through the pipe, not a group's signal
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)  # blocked by the parent while it spawned us
    try:
        verifier = Verifier(**kwargs)
    except Exception as err:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", err, {}))
        return
    conn.send(("ready", verifier.voxel_size, verifier.stats()))
    try:
        while True:
            try:
                while not conn.poll(0) and verifier.prepare_ahead():
                    pass  # idle: the map's keyframes prepared before their first check
                method, args = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                return
            if method == "close":
                conn.send(("ok", None))
                return
            try:
                value = getattr(verifier, method)(*args)
            except Exception as err:  # noqa: BLE001 - the caller gets the exception
                conn.send(("error", err, verifier.stats()))
            else:
                conn.send(("ok", value, verifier.stats()))
    finally:
        verifier.close()


class VerifierProcess:
    """A :class:`~mptf_ros.verification.Verifier` in a worker process (same arguments).

    Thread-safe: one request at a time goes through the pipe. ``restarts``: how often a dead
    worker was started again, at most ``max_restarts``.
    """

    def __init__(self, max_restarts: int = MAX_RESTARTS, **kwargs: Any) -> None:
        root = Path(kwargs.get("cache_root") or default_cache_root())
        self._journal, self._journal_lock = make_locked_folder(root)  # ours: reclaimed only when we are gone
        self._kwargs = {**kwargs, "journal": str(self._journal)}
        self._lock = threading.Lock()
        self._closed = False
        self._archive: MapClouds | None = None
        self._archive_args: tuple[str, str, dict[str, Any] | None] | None = None
        self._stats: dict[str, int] = {}
        self.restarts = 0
        self.max_restarts = int(max_restarts)
        self.last_failure: str | None = None
        try:
            self._start()
        except BaseException:
            self._remove_journal()
            raise

    @classmethod
    def from_config(cls, cfg: Any, sensor: Any) -> VerifierProcess:
        return cls(**Verifier.config_kwargs(cfg, sensor))

    @property
    def pid(self) -> int | None:
        return self._process.pid

    # -- the worker's life ------------------------------------------------------------------

    def _start(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # never fork a process with DDS threads
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child, self._kwargs), name="mptf_verifier", daemon=True)
        # The child inherits the signal mask through fork and exec: blocked, a Ctrl-C that
        # reaches the group while the worker starts stays pending until it ignores it.
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            self._process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        child.close()
        if not self._conn.poll(START_TIMEOUT_S):
            self._process.kill()
            raise VerificationError(f"the verification worker did not start in {START_TIMEOUT_S:.0f} s")
        kind, value, stats = self._receive()
        if kind == "error":
            self._process.join(5.0)
            raise value
        self.voxel_size, self._stats = float(value), stats
        if self._archive_args is not None:
            self._request("open_archive", *self._archive_args)

    def _gone(self) -> VerificationError:
        self._process.join(1.0)
        return VerificationError(
            f"the verification worker (pid {self._process.pid}) is gone, exit code {self._process.exitcode}")

    def _receive(self) -> tuple[str, Any]:
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            raise self._gone() from None

    def _request(self, method: str, *args: Any) -> Any:
        """One request to the live worker (the caller holds the lock); ``VerificationError``
        when the worker is gone."""
        try:
            self._conn.send((method, args))
        except OSError:  # BrokenPipeError among them
            raise self._gone() from None
        kind, value, stats = self._receive()
        self._stats = stats
        if kind == "error":
            raise value
        return value

    def _restart(self, why: VerificationError) -> None:
        """Start a new worker on the same journal, or raise ``why`` when the restarts are spent."""
        self._conn.close()
        if self.restarts >= self.max_restarts:
            self.last_failure = f"{why}; not started again after {self.max_restarts} restarts"
            raise VerificationError(self.last_failure) from None
        self.restarts += 1
        self.last_failure = f"{why}; started again ({self.restarts} of {self.max_restarts})"
        self._start()

    def _call(self, method: str, *args: Any) -> Any:
        with self._lock:
            if self._closed:
                raise VerificationError("the verification worker is closed")
            try:
                return self._request(method, *args)
            except VerificationError as err:
                if self._process.is_alive() or "is gone" not in str(err):
                    raise  # the request failed, the worker lives
                self._restart(err)
                return self._request(method, *args)  # once more, on the new worker

    # -- the Verifier interface the recognizer uses -----------------------------------------

    def check_keyframe(
        self, keyframe_id: int | None, xyz: np.ndarray, matches: list[tuple[int, float]], first_accepted: bool = False,
        priors: dict[int, np.ndarray] | None = None,
    ) -> list[VerificationResult | VerificationError | None]:
        return self._call("check_keyframe", keyframe_id, np.ascontiguousarray(xyz, dtype=np.float32), matches,
                          first_accepted, priors)

    def store_cloud(self, keyframe_id: int, xyz: np.ndarray) -> None:
        self._call("store_cloud", keyframe_id, np.ascontiguousarray(xyz, dtype=np.float32))

    def set_fitness_both_ways(self, on: bool) -> None:
        """As :meth:`Verifier.set_fitness_both_ways`; a restarted worker keeps it."""
        self._kwargs["fitness_both_ways"] = bool(on)
        self._call("set_fitness_both_ways", bool(on))

    def open_archive(self, map_path: str | Path, map_id: str, binding: dict[str, Any] | None) -> int:
        """As :meth:`Verifier.open_archive`; checked here first (``MapError``), then in the worker."""
        archive = MapClouds.open(map_path, map_id, binding)
        args = (str(map_path), map_id, binding)
        self._call("open_archive", *args)
        self._archive, self._archive_args = archive, args
        return len(archive)

    def save_map(self, map_path: str | Path, map_id: str, keys: list[int]) -> dict[str, Any]:
        """As :meth:`Verifier.save_map`, from the journal in this process: it works whether or
        not the worker lives. The lock keeps requests out meanwhile, so every journal file of a
        stored keyframe is complete."""
        with self._lock:
            def load(key: int) -> np.ndarray:
                path = self._journal / f"keyframe_{int(key)}.npy"
                if path.is_file():
                    try:
                        return np.load(path)
                    except (OSError, ValueError) as err:
                        raise CloudStoreError(f"journal cloud of keyframe {key} unreadable: {err}") from err
                if self._archive is not None and key in self._archive:
                    return self._archive.get(key)
                raise KeyError(key)

            binding = MapClouds.save(map_path, map_id, keys, load, self.voxel_size, self._archive)
            self._archive = MapClouds.open(map_path, map_id, binding)
            self._archive_args = (str(map_path), map_id, binding)
            if not self._closed and self._process.is_alive():
                try:  # the worker reads the map's clouds from the new manifest from now on
                    self._request("open_archive", *self._archive_args)
                except VerificationError:
                    pass  # it died; a restarted one opens the new manifest
            return binding

    def stats(self) -> dict[str, int]:
        """As :meth:`Verifier.stats`; while another thread's request is in the worker, the
        figures of the worker's last answer (every answer carries them): a caller such as the
        node's diagnostics timer must never wait behind a keyframe's checks, or the clouds
        arriving meanwhile pile up in the executor."""
        if not self._lock.acquire(blocking=False):
            return dict(self._stats)
        self._lock.release()
        return self._call("stats")

    def __len__(self) -> int:
        return int(self.stats()["clouds_stored"])

    def close(self) -> None:
        """Stop the worker and remove the journal; idempotent."""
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
            self._remove_journal()

    def _remove_journal(self) -> None:
        shutil.rmtree(self._journal, ignore_errors=True)
        self._journal_lock.close()
