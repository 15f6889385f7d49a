"""GICP verification in a worker process (mptf_ros.verification.worker): the same results as the
in-process Verifier, the recognizer's candidates unchanged, and a dead worker shows."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from test_recognizer import drive_clouds

from mptf_ros.config import RecognizerConfig
from mptf_ros.recognizer import PlaceRecognizer
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.verification.verifier import VerificationError, VerificationResult, Verifier
from mptf_ros.verification.worker import VerifierProcess


@pytest.fixture(scope="module")
def drive():  # noqa: ANN201
    return drive_clouds()


def _results(results: list) -> list:
    out = []
    for r in results:
        if isinstance(r, VerificationResult):
            out.append((r.accepted, r.reason, round(r.fitness, 9), np.round(r.T, 9).tolist()))
        else:
            out.append(r if r is None else type(r).__name__)
    return out


def test_the_worker_checks_like_the_verifier(drive, tmp_path: Path) -> None:  # noqa: ANN001
    clouds, _ = drive
    kwargs = Verifier.config_kwargs(RecognizerConfig().verification, SensorConfig.nuscenes())
    kwargs["cache_root"] = tmp_path
    here, there = Verifier(**kwargs), VerifierProcess(**kwargs)
    try:
        lap = len(clouds) // 2
        for i in range(6):
            here.store_cloud(i, clouds[i].xyz)
            there.store_cloud(i, clouds[i].xyz)
        # The first lap's keyframes 0..5 seen again, one far off, one never stored.
        matches = [(0, 0.0), (3, 0.2), (5, -0.1), (42, 0.0)]
        prior = np.eye(4)
        prior[:2, 3] = [0.5, -0.5]  # a localised robot's predicted pose, for one of them
        for query in (lap, lap + 3):
            a = here.check_keyframe(query, clouds[query].xyz, matches, priors={3: prior})
            b = there.check_keyframe(query, clouds[query].xyz, matches, priors={3: prior})
            assert _results(a) == _results(b)
            assert a[-1] is None and any(isinstance(r, VerificationResult) and r.accepted for r in a)
        assert there.stats() == here.stats()
        assert len(there) == 8
        here.set_fitness_both_ways(True)
        there.set_fitness_both_ways(True)
        a = here.check_keyframe(None, clouds[lap + 1].xyz, matches)
        assert _results(a) == _results(there.check_keyframe(None, clouds[lap + 1].xyz, matches))
        there._process.kill()  # a restarted worker keeps the setting
        there._process.join(10)
        assert _results(a) == _results(there.check_keyframe(None, clouds[lap + 1].xyz, matches))
    finally:
        here.close()
        there.close()


def test_stats_never_wait_behind_a_keyframes_checks(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """The node's diagnostics timer asks for the stats in the executor thread: waiting there
    behind a long verification piled up the clouds arriving meanwhile (a tenth of them dropped
    at 10 Hz in localisation). While a request is in the worker, the stats of its last answer."""
    import threading

    clouds, _ = drive
    worker = VerifierProcess(cache_root=tmp_path)
    try:
        far = clouds[0].xyz + np.array([60.0, 0.0, 0.0], dtype=np.float32)
        for i in range(3):
            worker.store_cloud(i, far)
        started, done = threading.Event(), threading.Event()

        def long_check() -> None:
            started.set()
            worker.check_keyframe(None, clouds[1].xyz, [(i % 3, 0.0) for i in range(150)])
            done.set()

        thread = threading.Thread(target=long_check)
        thread.start()
        started.wait(5.0)
        time.sleep(0.3)  # the request is in the worker now
        stats = worker.stats()
        assert not done.is_set(), "stats() waited for the checks to finish"
        assert stats["clouds_stored"] == 3
        thread.join(60.0)
        assert done.is_set() and worker.stats()["clouds_stored"] == 3
    finally:
        worker.close()


def test_bad_settings_are_refused_at_start() -> None:
    with pytest.raises(ValueError, match="inlier_distance"):
        VerifierProcess(inlier_distance=-1.0)


def test_close_removes_the_workers_spill_folder(drive, tmp_path: Path) -> None:  # noqa: ANN001
    clouds, _ = drive
    worker = VerifierProcess(max_clouds_in_memory=1, max_clouds_on_disk=10, cache_root=tmp_path)
    for i in range(4):
        worker.store_cloud(i, clouds[i].xyz)
    assert worker.stats()["clouds_stored"] == 4
    assert any(tmp_path.iterdir()), "nothing spilled"
    worker.close()
    worker.close()  # idempotent
    assert not worker._process.is_alive()
    assert not any(p.is_dir() and any(p.iterdir()) for p in tmp_path.iterdir())


def test_the_recognizer_publishes_the_same_candidates_with_a_worker(drive) -> None:  # noqa: ANN001
    clouds, _ = drive
    cfg = RecognizerConfig(descriptor="scan_context", exclude_recent_s=20.0, exclude_recent_frames=10)
    runs = []
    for in_process in (True, False):
        rec = PlaceRecognizer.from_config(cfg, verifier_process=not in_process)
        try:
            runs.append([(c.query_id, c.match_id, round(c.fitness, 9), round(c.x, 6), round(c.y, 6))
                         for cloud in clouds[: len(clouds) // 2 + 24] for c in rec.process(cloud)])
        finally:
            rec.close()
    assert runs[0], "no candidate"
    assert runs[0] == runs[1]


def test_a_dead_worker_is_started_again_and_keeps_every_cloud(drive) -> None:  # noqa: ANN001
    """A worker killed mid-run (out of memory, a stray kill) is started again on its journal:
    the keyframes stored before still verify, and the restart is counted. Once the restarts
    are spent, candidates go out unverified (never with an unchecked pose) and the reason is
    kept."""
    from mptf_ros.verification.worker import MAX_RESTARTS

    clouds, _ = drive
    cfg = RecognizerConfig(descriptor="scan_context", exclude_recent_s=20.0, exclude_recent_frames=10)
    rec = PlaceRecognizer.from_config(cfg, verifier_process=True)
    try:
        lap = len(clouds) // 2
        for cloud in clouds[:lap]:
            rec.process(cloud)
        rec.verifier._process.kill()
        rec.verifier._process.join(10)
        out = []
        for cloud in clouds[lap: lap + 6]:
            out += rec.process(cloud)
        assert out and rec.verifier.restarts == 1
        assert all(math.isfinite(c.fitness) for c in out), "the first lap's clouds were lost with the worker"
        assert rec.verification_failure is None and rec.stats.unverified == 0
        assert rec.verifier.max_restarts == MAX_RESTARTS
        rec.verifier.max_restarts = 1  # spent: the next death is the last
        rec.verifier._process.kill()
        rec.verifier._process.join(10)
        late = []
        for cloud in clouds[lap + 7: lap + 17]:
            late += rec.process(cloud)
        assert late, "the revisits were not even described"
        assert all(math.isnan(c.fitness) and math.isnan(c.x) for c in late)  # never a pose unchecked
        assert rec.stats.unverified >= len(late)
        assert "gone" in rec.verification_failure and "restarts" in rec.verification_failure
        with pytest.raises(VerificationError):
            rec.verifier.stats()
    finally:
        rec.close()
