"""The live pipeline: how a node keeps up with a sensor, without ROS.

Clouds arrive faster than GICP can check every candidate. :class:`LivePipeline` runs the
:class:`~mptf_ros.recognizer.PlaceRecognizer` in two threads so verification never delays
the next cloud:

- ``submit(item)`` puts an incoming cloud in a one-slot buffer: the newest cloud wins, a
  replaced one is counted as ``dropped`` (the sensor-data QoS of the node, never a queue
  without bound).
- The *describe* thread takes the newest cloud and runs the critical path
  (``load(item)`` decodes it and finds its pose, then ``PlaceRecognizer.describe``: gate,
  descriptor, query, insert).
- The *verify* thread takes the keyframes in order from a bounded queue and runs
  ``PlaceRecognizer.verify`` (store the cloud, GICP the matches); ``on_keyframe`` gets each
  keyframe with its candidates, in keyframe order. When more than ``queue_size`` keyframes
  wait, the oldest waiting one is not verified: its candidates are dropped
  (``on_overflow="drop"``, counted in ``verification_dropped``) or passed on without a pose
  (``"publish_unverified"``, counted in ``published_unverified``); its cloud is still stored.

The node publishes from ``on_keyframe``; ``mptf replay --rate`` feeds the same class at the
bag's pace, so what a replay at rate 1 reports is what the node does live.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mptf_ros.config import OVERFLOW_POLICIES
from mptf_ros.gate import DEGENERATE, SPARSE
from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.recognizer import Keyframe, PlaceRecognizer
from mptf_ros.sensors.pointcloud import Cloud

__all__ = ["LivePipeline", "PipelineCounters", "run_counters"]

#: Candidate latencies kept for the median and p95 (the newest).
LATENCY_WINDOW = 1000


@dataclass
class PipelineCounters:
    """What the pipeline did with the clouds it was given."""

    received: int = 0
    dropped: int = 0  # replaced in the one-slot buffer before the describe thread took them
    malformed: int = 0
    failed: int = 0  # a step raised: the cloud or keyframe was skipped, the pipeline went on
    keyframes: int = 0
    verified: int = 0
    verification_dropped: int = 0
    published_unverified: int = 0
    keyframes_with_candidates: int = 0
    queue_peak: int = 0
    latency_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=LATENCY_WINDOW))

    def latency_summary(self) -> dict[str, float | None]:
        """Median and p95 of the candidate latency (arrival of the cloud to ``on_keyframe``)."""
        values = list(self.latency_ms)
        if not values:
            return {"latency_ms_median": None, "latency_ms_p95": None}
        return {"latency_ms_median": float(np.median(values)), "latency_ms_p95": float(np.percentile(values, 95))}

    def to_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k != "latency_ms"}
        out.update(self.latency_summary())
        return out


def run_counters(stats: Any, pipeline: PipelineCounters | None = None) -> dict[str, Any]:
    """One flat set of counters of a run, under the names the node's ``/diagnostics`` and
    replay's ``summary.json`` share: the recognizer's (``RecognizerStats``) and, when the
    clouds went through a :class:`LivePipeline`, the pipeline's (``received``, ``dropped``,
    ``failed``, the verification queue, the candidate latency)."""
    out = {k: v for k, v in stats.to_dict().items() if k != "last_ms"}
    if pipeline is not None:
        p = pipeline.to_dict()
        out.update(received=p["received"], dropped=p["dropped"], malformed=p["malformed"], failed=p["failed"],
                   verification_dropped=p["verification_dropped"], published_unverified=p["published_unverified"],
                   verification_queue_peak=p["queue_peak"], latency_ms_median=p["latency_ms_median"],
                   latency_ms_p95=p["latency_ms_p95"])
    return out


@dataclass
class _Waiting:
    keyframe: Keyframe
    arrived: float
    extra: Any
    verify: bool = True


class LivePipeline:
    """Two worker threads around one recognizer (see the module docstring).

    ``load(item) -> (cloud, pose, extra)`` runs on the describe thread (``ValueError``: a
    malformed cloud, counted); ``on_keyframe(keyframe, candidates, verified, extra)`` runs on
    the verify thread in keyframe order; ``warn(text)`` hears about skipped clouds and
    failures; ``lock`` (optional) is held around ``describe``, so another thread may save the
    database between clouds.
    """

    def __init__(
        self,
        recognizer: PlaceRecognizer,
        load: Callable[[Any], tuple[Cloud, np.ndarray | None, Any]],
        on_keyframe: Callable[[Keyframe, list[LoopCandidate], bool, Any], None],
        *,
        queue_size: int = 10,
        on_overflow: str = "drop",
        warn: Callable[[str], None] | None = None,
        lock: threading.Lock | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if on_overflow not in OVERFLOW_POLICIES:
            raise ValueError(f"on_overflow must be one of {OVERFLOW_POLICIES}, got {on_overflow!r}")
        self.recognizer = recognizer
        self.load = load
        self.on_keyframe = on_keyframe
        self.queue_size = int(queue_size)
        self.on_overflow = on_overflow
        self.warn = warn or (lambda text: None)
        self.lock = lock or threading.Lock()
        self.clock = clock
        self.counters = PipelineCounters()
        self._slot: tuple[Any, float] | None = None
        self._slot_cond = threading.Condition()
        self._describing = False
        self._queue: collections.deque[_Waiting] = collections.deque()
        self._queue_cond = threading.Condition()
        self._verifying = False
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._describe_loop, name="mptf_describe", daemon=True),
                         threading.Thread(target=self._verify_loop, name="mptf_verify", daemon=True)]
        self._started = False

    # -- control ---------------------------------------------------------------------------

    def start(self) -> LivePipeline:
        if not self._started:
            self._started = True
            for t in self._threads:
                t.start()
        return self

    def submit(self, item: Any) -> None:
        """Hand over the newest cloud (returns at once; a cloud still waiting is dropped)."""
        with self._slot_cond:
            self.counters.received += 1
            if self._slot is not None:
                self.counters.dropped += 1
            self._slot = (item, self.clock())
            self._slot_cond.notify()

    @property
    def queue_length(self) -> int:
        """Keyframes waiting for the verify thread."""
        return len(self._queue)

    def idle(self) -> bool:
        """Nothing waiting or in hand in either thread."""
        with self._slot_cond, self._queue_cond:
            return self._slot is None and not self._describing and not self._queue and not self._verifying

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until :meth:`idle` (or ``timeout`` seconds); returns whether it is."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.idle():
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    def drain_waiting(self) -> None:
        """From the verify thread (inside ``on_keyframe``), with ``lock`` held: handle every
        keyframe still waiting now, in order, so that each keyframe of the database has its
        cloud stored (a save right after is complete)."""
        while True:
            with self._queue_cond:
                if not self._queue:
                    return
                w = self._queue.popleft()
            self._verify(w)

    def wait_verified(self, timeout: float = 60.0) -> bool:
        """From another thread, with ``lock`` held (no new keyframe): wait until the verify
        thread has handled every waiting keyframe; returns whether it did in time."""
        deadline = time.monotonic() + timeout
        while True:
            with self._queue_cond:
                if not self._queue and not self._verifying:
                    return True
            if time.monotonic() > deadline or not self._threads[1].is_alive():
                return False
            time.sleep(0.005)

    def stop(self, drain: bool = True, timeout: float = 60.0) -> None:
        """Stop both threads; with ``drain`` the cloud in the slot and every waiting keyframe
        are handled first."""
        if drain and self._started:
            self.wait_idle(timeout)
        self._stop.set()
        with self._slot_cond:
            self._slot_cond.notify_all()
        with self._queue_cond:
            self._queue_cond.notify_all()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout)

    # -- describe thread ------------------------------------------------------------------

    def _describe_loop(self) -> None:
        while True:
            with self._slot_cond:
                while self._slot is None and not self._stop.is_set():
                    self._slot_cond.wait(0.1)
                if self._slot is None:
                    return
                (item, arrived), self._slot = self._slot, None
                self._describing = True
            try:
                self._describe(item, arrived)
            except Exception as err:  # noqa: BLE001 - the pipeline keeps running; the error is counted
                self.counters.failed += 1
                self.warn(f"processing a cloud failed: {type(err).__name__}: {err}")
            finally:
                with self._slot_cond:
                    self._describing = False

    def _describe(self, item: Any, arrived: float) -> None:
        try:
            cloud, pose, extra = self.load(item)
        except ValueError as err:
            self.counters.malformed += 1
            self.warn(f"skipping a malformed PointCloud2: {err}")
            return
        rec = self.recognizer
        with self.lock:  # a keyframe in the database is in the queue too when the lock is free
            keyframe = rec.describe(cloud, pose)
            if keyframe is not None:
                self.counters.keyframes += 1
                with self._queue_cond:
                    waiting = [w for w in self._queue if w.verify]
                    if len(waiting) >= self.queue_size:
                        waiting[0].verify = False  # the oldest waiting keyframe is not verified
                    self._queue.append(_Waiting(keyframe, arrived, extra))
                    self.counters.queue_peak = max(self.counters.queue_peak, len(self._queue))
                    self._queue_cond.notify()
        gate = rec.last_gate
        if gate is not None and gate.reason in (SPARSE, DEGENERATE):
            self.warn(f"skipping a {gate.reason} cloud: {gate.describe(rec.gate)}")

    # -- verify thread --------------------------------------------------------------------

    def _verify_loop(self) -> None:
        while True:
            with self._queue_cond:
                while not self._queue and not self._stop.is_set():
                    self._queue_cond.wait(0.1)
                if not self._queue:
                    return
                w = self._queue.popleft()
                self._verifying = True
            try:
                self._verify(w)
            except Exception as err:  # noqa: BLE001 - a failed check drops that keyframe's candidates only
                self.counters.failed += 1
                self.warn(f"verifying keyframe {w.keyframe.id} failed: {type(err).__name__}: {err}")
            finally:
                with self._queue_cond:
                    self._verifying = False

    def _verify(self, w: _Waiting) -> None:
        rec, kf = self.recognizer, w.keyframe
        verified = w.verify or rec.verifier is None
        if verified:
            candidates = rec.verify(kf)
            self.counters.verified += 1
        elif self.on_overflow == "publish_unverified":
            candidates = rec.unverified(kf)
            self.counters.published_unverified += bool(candidates)
        else:
            rec.store_only(kf)
            candidates = []
            self.counters.verification_dropped += bool(kf.matches)
        if candidates:
            self.counters.keyframes_with_candidates += 1
        self.on_keyframe(kf, candidates, verified, w.extra)
        if candidates:
            self.counters.latency_ms.append((self.clock() - w.arrived) * 1e3)
