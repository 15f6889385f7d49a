"""LivePipeline: the node's two threads give replay's candidates; drops and overflow are counted."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_recognizer import drive_clouds

from mptf_ros.config import RecognizerConfig
from mptf_ros.live import LivePipeline
from mptf_ros.recognizer import PlaceRecognizer
from mptf_ros.sensors.pointcloud import Cloud

CFG = RecognizerConfig(descriptor="scan_context", exclude_recent_s=20.0, exclude_recent_frames=10)


@pytest.fixture(scope="module")
def drive() -> tuple[list[Cloud], list[np.ndarray]]:
    return drive_clouds(laps=2, side=30.0)


def rows(cands: list) -> list[tuple]:  # noqa: ANN001
    return [tuple(round(float(v), 9) for v in (c.query_id, c.match_id, c.distance, c.yaw, c.x, c.y, c.fitness))
            for c in cands]


class Recorder:
    """``on_keyframe`` of a test: every call in order, with the thread it came from."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, list, bool]] = []
        self.threads: set[str] = set()

    def __call__(self, keyframe, cands, verified, extra) -> None:  # noqa: ANN001
        self.calls.append((keyframe.id, cands, verified))
        self.threads.add(threading.current_thread().name)


def test_candidates_equal_processing_in_turn_when_nothing_is_dropped(drive) -> None:  # noqa: ANN001
    clouds, _ = drive
    in_turn = PlaceRecognizer.from_config(CFG)
    expected = [c for cloud in clouds for c in in_turn.process(cloud)]
    assert any(c.has_pose for c in expected), "the drive must give verified candidates"

    record = Recorder()
    pipeline = LivePipeline(PlaceRecognizer.from_config(CFG), lambda cloud: (cloud, None, None), record).start()
    for cloud in clouds:
        pipeline.submit(cloud)
        assert pipeline.wait_idle(60)  # one at a time: nothing is dropped
    pipeline.stop()
    got = [c for _, cands, _ in record.calls for c in cands]
    assert rows(got) == rows(expected)
    assert [k for k, _, _ in record.calls] == list(range(len(clouds)))  # every keyframe, in order
    assert record.threads == {"mptf_verify"}
    p = pipeline.counters
    assert (p.received, p.dropped, p.keyframes, p.verified, p.verification_dropped) == (len(clouds), 0, len(clouds), len(clouds), 0)
    assert len(p.latency_ms) == sum(bool(cands) for _, cands, _ in record.calls) > 0


def test_newest_cloud_wins_and_drops_are_counted(drive) -> None:  # noqa: ANN001
    clouds, _ = drive
    gate = threading.Event()

    def slow_load(cloud: Cloud) -> tuple[Cloud, None, None]:
        gate.wait(30)  # the describe thread is busy until the test lets it go
        return cloud, None, None

    record = Recorder()
    pipeline = LivePipeline(PlaceRecognizer.from_config(CFG.replace(verification={"icp": False})), slow_load, record).start()
    pipeline.submit(clouds[0])
    time.sleep(0.2)  # the describe thread holds cloud 0
    for cloud in clouds[1:6]:
        pipeline.submit(cloud)  # each replaces the one before in the slot
    gate.set()
    pipeline.stop()
    assert pipeline.counters.received == 6 and pipeline.counters.dropped == 4
    assert pipeline.recognizer.database.stamps.tolist() == pytest.approx([clouds[0].stamp_s, clouds[5].stamp_s])


@pytest.mark.parametrize("policy", ["drop", "publish_unverified"])
def test_overflow_handles_the_oldest_waiting_keyframe(drive, policy: str) -> None:  # noqa: ANN001
    clouds, _ = drive
    lap = len(clouds) // 2
    release = threading.Event()
    record = Recorder()

    def on_keyframe(keyframe, cands, verified, extra) -> None:  # noqa: ANN001
        release.wait(60)  # the verify thread is stuck publishing until the test lets it go
        record(keyframe, cands, verified, extra)

    cfg = CFG.replace(verification={"queue_size": 3, "on_overflow": policy})
    pipeline = LivePipeline(PlaceRecognizer.from_config(cfg), lambda cloud: (cloud, None, None), on_keyframe,
                            queue_size=3, on_overflow=policy).start()
    for cloud in clouds:
        pipeline.submit(cloud)
        while pipeline.counters.keyframes + pipeline.counters.dropped < pipeline.counters.received:
            time.sleep(0.002)  # every cloud described, none dropped in the slot
    release.set()
    pipeline.stop()
    p = pipeline.counters
    assert p.dropped == 0 and p.keyframes == len(clouds)
    assert [k for k, _, _ in record.calls] == list(range(len(clouds)))  # still every keyframe, in order
    verified = [k for k, _, v in record.calls if v]
    assert len(verified) == 1 + 3  # the one in hand, then the newest queue_size
    assert verified[1:] == list(range(len(clouds) - 3, len(clouds)))
    unverified_cands = [c for _, cands, v in record.calls if not v for c in cands]
    had_matches = sum(1 for k, _, v in record.calls if not v and k >= lap)  # revisits have matches
    if policy == "drop":
        assert unverified_cands == [] and p.verification_dropped >= had_matches - 2 > 0
        assert p.published_unverified == 0
    else:
        assert unverified_cands and all(not c.has_pose and np.isnan(c.fitness) for c in unverified_cands)
        assert p.published_unverified == sum(bool(cands) for _, cands, v in record.calls if not v)
        assert p.verification_dropped == 0
    # the clouds of skipped keyframes were still stored: later checks can use them
    assert len(pipeline.recognizer.verifier) == len(clouds)


def test_a_failing_step_is_counted_and_the_pipeline_goes_on(drive) -> None:  # noqa: ANN001
    clouds, _ = drive

    def load(cloud: Cloud) -> tuple[Cloud, None, None]:
        if cloud is clouds[2]:
            raise ValueError("a malformed message")
        if cloud is clouds[4]:
            raise RuntimeError("something else broke")
        return cloud, None, None

    warnings: list[str] = []
    record = Recorder()
    pipeline = LivePipeline(PlaceRecognizer.from_config(CFG), load, record, warn=warnings.append).start()
    for cloud in clouds[:8]:
        pipeline.submit(cloud)
        pipeline.wait_idle(60)
    pipeline.stop()
    p = pipeline.counters
    assert (p.malformed, p.failed, p.keyframes) == (1, 1, 6)
    assert any("malformed" in w for w in warnings) and any("RuntimeError: something else broke" in w for w in warnings)
