"""The transport-free core: cloud -> descriptor -> database query -> loop candidates -> insert.

The ROS node, ``mptf replay`` and ``mptf slam`` all feed :class:`PlaceRecognizer` one decoded
cloud at a time (with the LiDAR pose when odometry is known). The work is split in two steps
so a live node can run them in two threads:

1. :meth:`PlaceRecognizer.describe` (the critical path, per cloud): the cloud gate (sparse and
   degenerate clouds are skipped and counted), the keyframe policy, the descriptor's vector,
   the database query, rerank and threshold, and (in ``mapping`` mode) the insert. It returns
   a :class:`Keyframe` holding the accepted matches, or ``None``.
2. :meth:`PlaceRecognizer.verify` (off the critical path, in keyframe order): stores the
   keyframe's cloud for later checks and registers its matches with GICP, returning the loop
   candidates that passed.

:meth:`PlaceRecognizer.process` runs both in a row. Verification of keyframe k needs only
k's cloud and the clouds of its matches, which are older than the exclusion window, so the
candidates are the same whether the two steps run in a row or in two threads. No ROS import
here (a test checks it).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.descriptors.base import Descriptor
from mptf_ros.gate import DEGENERATE, SPARSE, CloudGate, GateResult
from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.poses import invert, pose_from_xyzrpy, quat_from_matrix, relative_in_base, yaw_matrix, yaw_of
from mptf_ros.sensors.pointcloud import Cloud
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.verification.verifier import VerificationError, VerificationResult

__all__ = ["PlaceRecognizer", "RecognizerStats", "RecognizerError", "Keyframe", "KeyframePolicy", "LocalisationFix",
           "predicted_lidar_pose"]

NAN = math.nan
#: In localization the descriptor's default threshold is widened by this much (the shipped
#: nuScenes file: 1.0 -> 1.25, a file without its own threshold 0.8 -> 1.0), chosen with the other localization defaults on validation towns 5161 and 5162
#: (docs/node.md): every match is verified, and the first that passes gives the pose.
LOCALIZATION_THRESHOLD_SCALE = 1.25
#: ... and by this much instead (the shipped nuScenes file: 1.0 -> 1.4) when the map was made
#: with another sensor than the clouds': descriptors of one place seen by two LiDARs lie
#: further apart (the right map keyframe still ranks first), and verification measures the
#: fitness both ways. Chosen on validation town 7170 (an HDL-32E map, OS1-64 and VLP-16
#: drives; docs/sensors.md).
CROSS_SENSOR_THRESHOLD_SCALE = 1.4
#: Localization tracking (``_tracked_order``): keyframes a verified pose stays the prior, and
#: the radius around the predicted pose whose matches are checked first (from the prediction).
TRACK_KEYFRAMES = 10
#: The same with odometry, which carries the pose much further (its drift, a few metres over
#: hundreds, stays within the coarse GICP's reach); a drive that leaves the map and comes back
#: is found again from the prediction.
TRACK_ODOM_KEYFRAMES = 60
TRACK_RADIUS_M = 20.0
#: Localised, the map keyframe nearest the predicted pose within this radius is verified too.
TRACK_NEAREST_M = 9.0


@dataclass(frozen=True)
class LocalisationFix:
    """A verified localisation: the query keyframe, its stamp, its LiDAR pose in the map and
    its odometry pose (None without odometry)."""

    keyframe_id: int
    stamp_s: float
    lidar: np.ndarray
    odom: np.ndarray | None


class RecognizerError(ValueError):
    """The recognizer cannot be built or used as configured."""


@dataclass
class RecognizerStats:
    """Counters for diagnostics; ``last_ms`` holds the step timings of the last keyframe."""

    clouds: int = 0
    skipped_sparse: int = 0
    skipped_degenerate: int = 0
    not_keyframe: int = 0
    keyframes: int = 0
    inserted: int = 0
    keyframes_with_candidates: int = 0
    candidates: int = 0
    rejected_by_threshold: int = 0
    rejected_by_verification: int = 0
    rejected_degenerate_registration: int = 0
    unverified: int = 0
    #: localization: matches added because they lay nearest the predicted pose
    tracked_matches: int = 0
    #: localization: initial poses told (``seed_pose``)
    initial_poses: int = 0
    last_ms: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class KeyframePolicy:
    """Every ``every_n``-th usable cloud, or, when poses are given and ``distance > 0``, the
    first cloud after travelling ``distance`` metres."""

    def __init__(self, every_n: int = 1, distance: float = 0.0) -> None:
        if every_n < 1 or not (math.isfinite(distance) and distance >= 0):
            raise RecognizerError(f"need keyframe_every_n >= 1 and keyframe_distance >= 0, got {every_n}, {distance}")
        self.every_n = int(every_n)
        self.distance = float(distance)
        self._usable = 0
        self._last_position: np.ndarray | None = None

    def __call__(self, pose: np.ndarray | None) -> bool:
        """Whether the next usable cloud is a keyframe (updates the policy's state)."""
        self._usable += 1
        if pose is not None and self.distance > 0:
            position = np.asarray(pose, dtype=np.float64)[:3, 3]
            if self._last_position is not None and np.linalg.norm(position - self._last_position) < self.distance:
                return False
            self._last_position = position
            return True
        return (self._usable - 1) % self.every_n == 0


@dataclass
class Keyframe:
    """A described keyframe on its way to publication: what the critical path found.

    ``matches``: ``(database Match, distance, yaw)`` under the threshold, best first, at most
    as many as will be verified or published. ``inserted``: it went into the database
    (mapping mode), so its cloud must be stored for later checks.
    """

    id: int
    cloud: Cloud
    pose: np.ndarray | None
    matches: list[tuple[Any, float, float]]
    inserted: bool
    ms: dict[str, float] = field(default_factory=dict)
    #: match id -> covariance of the verified registration (6x6, x y z roll pitch yaw, the
    #: query LiDAR frame), for the candidates that passed
    covariances: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def stamp_s(self) -> float:
        return self.cloud.stamp_s


class PlaceRecognizer:
    """Loop-candidate detection over a stream of clouds.

    ``descriptor``: a :mod:`mptf_ros.descriptors` descriptor; ``database``: a ``DescriptorDatabase``
    of that descriptor; ``verifier``: a ``verification.Verifier`` (``None``: yaw only, pose and
    fitness NaN); ``mode``: ``mapping`` (query, then insert) or ``localization`` (query
    only). At most ``top_k`` candidates under ``distance_threshold`` (``None`` = the back
    end's default) are kept, and with a verifier only the best ``max_verified`` are
    registered. ``lidar_to_base``: the LiDAR's 4x4 pose in the base frame; candidate poses
    are expressed in the base frame. ``publish_unverified``: with a verifier, whether a
    candidate that could not be checked (no cloud of its match, an unreadable one, no worker)
    is returned without a pose (NaN) or dropped; counted in ``unverified`` either way.
    ``map_lock``: the write lock of the map file this recognizer saves to, released by
    :meth:`close`.
    """

    def __init__(
        self,
        descriptor: Descriptor,
        database: Any,
        verifier: Any = None,
        *,
        mode: str = "mapping",
        top_k: int = 5,
        distance_threshold: float | None = None,
        max_verified: int = 2,
        tracked_verified: int | None = None,
        keyframes: KeyframePolicy | None = None,
        gate: CloudGate | None = None,
        lidar_to_base: np.ndarray | None = None,
        publish_unverified: bool = True,
        map_lock: Any = None,
    ) -> None:
        if mode not in ("mapping", "localization"):
            raise RecognizerError(f"mode must be mapping or localization, got {mode!r}")
        tracked_verified = max_verified if tracked_verified is None else tracked_verified
        if top_k < 1 or max_verified < 1 or tracked_verified < 1:
            raise RecognizerError(f"need top_k, max_verified and tracked_verified >= 1, got {top_k}, {max_verified}, "
                                  f"{tracked_verified}")
        if mode == "localization" and len(database) == 0:
            raise RecognizerError("localization mode needs a map: load a database with entries (database_path)")
        self.descriptor = descriptor
        self.database = database
        self.verifier = verifier
        self.mode = mode
        self.top_k = int(top_k)
        default = float(descriptor.default_distance_threshold)
        if mode == "localization":  # the map is queried only: let verification decide on more matches
            default *= LOCALIZATION_THRESHOLD_SCALE
        self.distance_threshold = default if distance_threshold is None else float(distance_threshold)
        self._threshold_is_default = distance_threshold is None
        self.max_verified = int(max_verified)
        self.tracked_verified = int(tracked_verified)
        #: localization: the last two verified poses, oldest first
        self._fixes: list[LocalisationFix] = []
        self.keyframes = keyframes or KeyframePolicy()
        self.gate = gate or CloudGate(min_range=descriptor.sensor.min_range, max_range=descriptor.sensor.max_range)
        self.lidar_to_base = np.eye(4) if lidar_to_base is None else np.asarray(lidar_to_base, dtype=np.float64)
        self.publish_unverified = bool(publish_unverified)
        self.map_lock = map_lock
        self.stats = RecognizerStats()
        #: the id of the last keyframe ``describe`` made (None when the last cloud was none)
        self.last_keyframe_id: int | None = None
        #: the gate's verdict on the last cloud
        self.last_gate: GateResult | None = None
        #: why verification last failed as a whole (its worker process gone), None while it works
        self.verification_failure: str | None = None
        self._local_id = int(database.next_keyframe_id)
        #: the map file the database was loaded from ("" for one made here), for log lines
        self.database_path = ""

    @classmethod
    def from_config(cls, cfg: Any, log: Any = None, verifier_process: bool = False, warn: Any = None) -> PlaceRecognizer:
        """Build from a ``config.RecognizerConfig``: the descriptor, the database (loaded from
        ``database_path`` when that file exists; ``log(line)`` hears how the config changed a
        loaded map, ``warn(line)`` (default ``log``) why its keyframe clouds cannot be used and
        what follows), the verifier and the gate. A mapping run that saves to
        ``database_path`` holds the map's write lock (one writer per map) and first removes
        what an interrupted save left. ``verifier_process``: GICP runs in a worker process
        (:class:`~mptf_ros.verification.worker.VerifierProcess`), as the live node needs it, so
        verification never holds the describe thread's GIL."""
        from mptf_ros.database import MapLock, open_database, remove_stale_saves
        from mptf_ros.database.descriptor_database import clouds_sensor
        from mptf_ros.descriptors import make_descriptor
        from mptf_ros.verification.cloud_store import MapClouds, MapError

        say = log or (lambda line: None)
        warn = warn or say
        descriptor = make_descriptor(cfg)
        lock = MapLock(cfg.database_path).acquire() if cfg.database_path and cfg.mode == "mapping" else None
        verifier = None
        try:
            database = open_database(cfg, descriptor, log)
            if lock is not None and not database.map_id:  # a file saved before maps had an identity
                import uuid

                database.map_id = uuid.uuid4().hex
                say(f"map {cfg.database_path}: saved by an older mptf_ros, it gets a map id now (its old keyframe "
                    "clouds are not used and are removed at its next save)")
            if lock is not None and Path(cfg.database_path).exists():
                remove_stale_saves(Path(cfg.database_path))
                MapClouds.collect_garbage(cfg.database_path, database.map_id, database.clouds)
            if cfg.verification.icp:
                from mptf_ros.verification.verifier import Verifier

                if verifier_process:
                    from mptf_ros.verification.worker import VerifierProcess

                    verifier = VerifierProcess.from_config(cfg.verification, descriptor.sensor)
                else:
                    verifier = Verifier.from_config(cfg.verification, descriptor.sensor)
                if cfg.database_path and len(database):
                    try:  # a saved map's clouds: its keyframes can be verified against
                        held = verifier.open_archive(cfg.database_path, database.map_id, database.clouds)
                    except MapError as err:
                        warn(f"map {cfg.database_path}: {err}; {_unverifiable(cfg)}")
                    else:
                        missing = len(database) - held
                        say(f"map {cfg.database_path}: keyframe clouds of {held} of {len(database)} keyframes"
                            + (f" ({missing} without: {_unverifiable(cfg)})" if missing > 0 else ""))
        except BaseException:
            if verifier is not None:
                verifier.close()
            if lock is not None:
                lock.release()
            raise
        gate = CloudGate(cfg.min_points, cfg.min_extent, cfg.min_occupied_cells,
                         descriptor.sensor.min_range, descriptor.sensor.max_range)
        rec = cls(
            descriptor,
            database,
            verifier,
            mode=cfg.mode,
            top_k=cfg.top_k,
            distance_threshold=cfg.threshold,
            max_verified=cfg.verification.max_candidates,
            tracked_verified=cfg.verification.tracked_candidates,
            keyframes=KeyframePolicy(cfg.keyframe_every_n, cfg.keyframe_distance),
            gate=gate,
            lidar_to_base=pose_from_xyzrpy(cfg.lidar_to_base),
            publish_unverified=cfg.publish_unverified,
            map_lock=lock,
        )
        rec.database_path = str(cfg.database_path or "")
        rec._fit_to_map_sensor(clouds_sensor(descriptor))
        return rec

    def _fit_to_map_sensor(self, sensor: str | None) -> None:
        """A map whose clouds are another sensor's than ``sensor`` (the queries') is verified
        with the fitness measured both ways (``Registrar.set_fitness_both_ways``) and, in
        localization with the default threshold, matched under the wider
        :data:`CROSS_SENSOR_THRESHOLD_SCALE` (verification decides; without it nothing changes)."""
        # without a verifier nothing would check a wider match: then nothing changes
        if self.verifier is None or not (sensor and self.database.sensor and self.database.sensor != sensor
                                         and len(self.database)):
            return
        self.verifier.set_fitness_both_ways(True)
        if self.mode == "localization" and self._threshold_is_default:
            self.distance_threshold = float(self.descriptor.default_distance_threshold) * CROSS_SENSOR_THRESHOLD_SCALE

    def use_sensor(self, sensor: SensorConfig, log: Any = None) -> None:
        """The clouds come from ``sensor`` (told by the first clouds, when the recognizer was
        built before them with ``sensor: auto``): the descriptor projects with its intensity
        units, or refuses a sensor its model does not serve (:class:`DescriptorError`, one
        line). A new map records the sensor; a loaded map made with another sensor is used as
        it is, and ``log(line)`` hears one line about it."""
        from mptf_ros.database import sensor_note

        use = getattr(self.descriptor, "use_input_sensor", None)
        if use is not None:
            use(sensor)
        if len(self.database) == 0:
            self.database.sensor = sensor.name
            return
        note = sensor_note(self.database, sensor.name, self.database_path or None)
        if note and log is not None:
            log(note)
        before = self.distance_threshold
        self._fit_to_map_sensor(sensor.name)
        if log is not None and self.distance_threshold != before:
            # the start line printed the threshold before the clouds told the sensor
            log(f"match threshold {self.distance_threshold:g} in this map of another sensor "
                f"({CROSS_SENSOR_THRESHOLD_SCALE:g} x the model's {self.descriptor.default_distance_threshold:g}; "
                f"verification decides)")

    # ------------------------------------------------------------------------------------

    def process(self, cloud: Cloud, pose: np.ndarray | None = None) -> list[LoopCandidate]:
        """Handle one cloud end to end; return its loop candidates (best first, maybe none)."""
        keyframe = self.describe(cloud, pose)
        return [] if keyframe is None else self.verify(keyframe)

    def describe(self, cloud: Cloud, pose: np.ndarray | None = None) -> Keyframe | None:
        """The critical path of one cloud: gate, keyframe policy, descriptor, query, insert.

        ``pose``: the LiDAR's 4x4 pose in the odometry frame at the cloud's stamp, or ``None``.
        Returns the :class:`Keyframe` (its matches still to verify), or ``None`` for a cloud
        that is skipped (sparse, degenerate) or not a keyframe.
        """
        self.stats.clouds += 1
        self.last_keyframe_id = None
        self.last_gate = self.gate.check(cloud)
        if self.last_gate.reason == SPARSE:
            self.stats.skipped_sparse += 1
            return None
        if self.last_gate.reason == DEGENERATE:
            self.stats.skipped_degenerate += 1
            return None
        if not self.keyframes(pose):
            self.stats.not_keyframe += 1
            return None
        self.stats.keyframes += 1
        ms: dict[str, float] = {}
        t0 = time.perf_counter()
        inputs = self.descriptor.project(cloud)
        t1 = time.perf_counter()
        vector, signature = self.descriptor.embed(inputs)
        t2 = time.perf_counter()
        ms["projection"], ms["descriptor"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3
        stamp = cloud.stamp_s
        matches = []
        if len(self.database):
            # localization: the map is another session whose clock may overlap ours
            matches = self.database.query(
                vector, stamp, k=self.descriptor.search_k(self.top_k), exclude=self.mode == "mapping"
            )
        ranked = self.descriptor.rerank(vector, signature, matches)
        limit = self.top_k if self.verifier is None else min(self.top_k, self.max_verified)
        accepted = [r for r in ranked if r[1] < self.distance_threshold][:limit]
        self.stats.rejected_by_threshold += min(len(ranked), limit) - len(accepted)
        if self.mode == "localization" and self.verifier is not None:
            accepted = self._with_tracked_match(accepted, vector, signature, stamp, pose)
        t3 = time.perf_counter()
        ms["query"] = (t3 - t2) * 1e3
        if self.mode == "mapping":
            keyframe_id = int(self.database.add(vector, stamp, pose=pose, signature=signature))
            self.stats.inserted += 1
        else:
            keyframe_id = self._local_id
            self._local_id += 1
        ms["insert"] = (time.perf_counter() - t3) * 1e3
        self.last_keyframe_id = keyframe_id
        self.stats.last_ms = ms
        return Keyframe(keyframe_id, cloud, pose, accepted, self.mode == "mapping", ms)

    def verify(self, keyframe: Keyframe) -> list[LoopCandidate]:
        """Store the keyframe's cloud and check its matches: the candidates that pass."""
        t0 = time.perf_counter()
        out: list[LoopCandidate] = []
        results: list[Any] = [None] * len(keyframe.matches)
        if self.verifier is not None:
            priors: dict[int, np.ndarray] = {}
            if self.mode == "localization":
                keyframe.matches, priors = self._tracked_order(keyframe)
            pairs = [(int(match.keyframe_id), float(yaw)) for match, _, yaw in keyframe.matches]
            try:  # localisation needs one verified pose: the best match that passes
                results = self.verifier.check_keyframe(keyframe.id if keyframe.inserted else None,
                                                       keyframe.cloud.xyz, pairs, first_accepted=self.mode == "localization",
                                                       priors=priors)
            except VerificationError as err:  # the verification worker is gone: nothing checked
                self.verification_failure = str(err)
        for (match, distance, yaw), result in zip(keyframe.matches, results):
            T, fitness = None, NAN
            if isinstance(result, VerificationResult):
                if not result.accepted:
                    self.stats.rejected_by_verification += 1
                    self.stats.rejected_degenerate_registration += result.reason == "degenerate"
                    continue
                T, fitness, yaw = result.T, result.fitness, result.yaw
                if result.covariance is not None:
                    keyframe.covariances[int(match.keyframe_id)] = result.covariance
            elif self.verifier is not None:  # no stored cloud, an unreadable one, no worker
                self.stats.unverified += 1
                if not self.publish_unverified:
                    continue
            out.append(self._candidate(keyframe, match, distance, yaw, T, fitness))
            if T is not None and self.mode == "localization":
                at = self.database.pose(int(match.keyframe_id))
                if at is not None:
                    fix = LocalisationFix(keyframe.id, keyframe.stamp_s, np.asarray(at, dtype=np.float64) @ T, keyframe.pose)
                    self._fixes = [*self._fixes[-1:], fix]
        keyframe.ms["verify"] = (time.perf_counter() - t0) * 1e3
        self._count(out)
        return out

    def seed_pose(self, base_in_map: np.ndarray, stamp_s: float, odom: np.ndarray | None = None) -> None:
        """Localization: the robot's base is at ``base_in_map`` (4x4, in the map's frame) at
        ``stamp_s``, as an operator (RViz's 2D Pose Estimate on ``/initialpose``) or another
        localiser says. Tracking starts from it as from a verified pose: the next keyframes
        check the map keyframe nearest it first, whatever the descriptor finds, and GICP
        decides as ever. ``odom``: the LiDAR's odometry pose at that stamp, when known."""
        if self.mode != "localization":
            raise RecognizerError("an initial pose is for localization mode")
        T = np.asarray(base_in_map, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not math.isfinite(stamp_s):
            raise RecognizerError(f"an initial pose must be a finite 4x4 pose with a finite stamp, got shape {T.shape}")
        odom = None if odom is None else np.asarray(odom, dtype=np.float64)
        self._fixes = [LocalisationFix(self._local_id - 1, float(stamp_s), T @ self.lidar_to_base, odom)]
        self.stats.initial_poses += 1

    def _with_tracked_match(self, accepted: list[Any], vector: np.ndarray, signature: np.ndarray, stamp: float,
                            pose: np.ndarray | None) -> list[Any]:
        """Localised, the map keyframe nearest the predicted pose (within ``TRACK_NEAREST_M``)
        joins the matches to verify when the descriptor did not propose it, whatever its
        descriptor distance: the robot is there unless the prediction is wrong, and GICP from
        the prediction decides as for any match."""
        predicted = predicted_lidar_pose(self._fixes, self._local_id, stamp, pose)
        if predicted is None:
            return accepted
        found = self.database.match_near(vector, predicted[:2, 3], TRACK_NEAREST_M)
        if found is None or any(int(m.keyframe_id) == found.keyframe_id for m, _, _ in accepted):
            return accepted
        tracked = self.descriptor.rerank(vector, signature, [found])
        self.stats.tracked_matches += len(tracked)
        return tracked + accepted

    def _tracked_order(self, keyframe: Keyframe) -> tuple[list[Any], dict[int, np.ndarray]]:
        """Localization: the matches to check, in order, and the predicted ``T_match_query`` of
        each near one. While localised (:func:`predicted_lidar_pose` gives a pose) the robot is
        near its prediction: the matches within ``TRACK_RADIUS_M`` of it first, nearest first,
        each with the prediction as its GICP start, then the farther ones, at most
        ``tracked_verified`` in all (each failed check costs a GICP); lost, all ``max_verified``
        are tried in the descriptor's order."""
        predicted = predicted_lidar_pose(self._fixes, keyframe.id, keyframe.stamp_s, keyframe.pose)
        if predicted is None:
            return keyframe.matches, {}
        near, far, priors = [], [], {}
        for m in keyframe.matches:
            pose = self.database.pose(int(m[0].keyframe_id))
            d = math.inf if pose is None else math.hypot(pose[0, 3] - predicted[0, 3], pose[1, 3] - predicted[1, 3])
            if d <= TRACK_RADIUS_M:
                near.append((d, m))
                priors[int(m[0].keyframe_id)] = invert(np.asarray(pose, dtype=np.float64)) @ predicted
            else:
                far.append(m)
        near.sort(key=lambda dm: dm[0])
        return ([m for _, m in near] + far)[:self.tracked_verified], priors

    def unverified(self, keyframe: Keyframe) -> list[LoopCandidate]:
        """The keyframe's matches as candidates without a check (NaN pose and fitness); its
        cloud is still stored (not prepared) so later keyframes can be checked against it."""
        self._store(keyframe)
        out = [self._candidate(keyframe, m, d, y, None, NAN) for m, d, y in keyframe.matches]
        self.stats.unverified += len(out)
        self._count(out)
        return out

    def store_only(self, keyframe: Keyframe) -> None:
        """Drop the keyframe's matches unpublished, but store its cloud for later checks."""
        self._store(keyframe)

    def _store(self, keyframe: Keyframe) -> None:
        if self.verifier is not None and keyframe.inserted:
            try:
                self.verifier.store_cloud(keyframe.id, keyframe.cloud.xyz)
            except VerificationError as err:  # the worker is gone; later checks see no cloud
                self.verification_failure = str(err)

    def _count(self, candidates: list[LoopCandidate]) -> None:
        if candidates:
            self.stats.keyframes_with_candidates += 1
            self.stats.candidates += len(candidates)

    def _candidate(self, keyframe: Keyframe, match: Any, distance: float, yaw: float,
                   T: np.ndarray | None, fitness: float) -> LoopCandidate:
        if T is None:
            x = y = z = qx = qy = qz = qw = NAN
        else:
            Tb = relative_in_base(T, self.lidar_to_base)
            x, y, z = (float(v) for v in Tb[:3, 3])
            qx, qy, qz, qw = quat_from_matrix(Tb[:3, :3])
        return LoopCandidate(
            query_stamp=float(keyframe.stamp_s), match_stamp=float(match.stamp_s), query_id=int(keyframe.id),
            match_id=int(match.keyframe_id), distance=float(distance), yaw=float(yaw),
            x=x, y=y, z=z, qx=qx, qy=qy, qz=qz, qw=qw, fitness=float(fitness),
        )

    def save_database(self, path: str | Path) -> Path:
        """Save the map at ``path`` (through a symbolic link to its target): with verification
        the keyframe clouds first (``<path>.clouds/``, so a later localisation in this map can
        verify its candidates), then the database, which records exactly that cloud store,
        each atomically; then what no saved map refers to is removed. A crash, a full disk or
        a kill at any instant leaves the previous map with its clouds or the new one with its
        clouds, never a mix."""
        from mptf_ros.verification.cloud_store import MapClouds

        binding = None
        if self.verifier is not None:
            binding = self.verifier.save_map(path, self.database.map_id, [int(k) for k in self.database.keyframe_ids])
        self.database.save(path, clouds=binding)
        MapClouds.collect_garbage(path, self.database.map_id, binding)
        return Path(path)

    def close(self) -> None:
        try:
            if self.verifier is not None:
                self.verifier.close()
        finally:
            if self.map_lock is not None:
                self.map_lock.release()


def predicted_lidar_pose(fixes: list[LocalisationFix], keyframe_id: int, stamp_s: float,
                         odom: np.ndarray | None) -> np.ndarray | None:
    """The LiDAR's pose in the map at keyframe ``keyframe_id`` (``stamp_s``, odometry pose
    ``odom`` or None), carried forward from the last verified one of ``fixes`` (oldest
    first): by the odometry when both have an odometry pose, else at the velocity between
    the last two fixes (yaw and horizontal translation, in the LiDAR's frame), else where the
    last one was. None without a fix in the last ``TRACK_KEYFRAMES`` keyframes."""
    if not fixes:
        return None
    last = fixes[-1]
    if last.odom is not None and odom is not None:
        if keyframe_id - last.keyframe_id > TRACK_ODOM_KEYFRAMES:
            return None
        return last.lidar @ invert(last.odom) @ np.asarray(odom, dtype=np.float64)
    if keyframe_id - last.keyframe_id > TRACK_KEYFRAMES:
        return None
    if len(fixes) >= 2:
        first = fixes[-2]
        dt = last.stamp_s - first.stamp_s
        if dt > 0 and last.keyframe_id - first.keyframe_id <= TRACK_KEYFRAMES:
            return last.lidar @ _planar_power(invert(first.lidar) @ last.lidar, (stamp_s - last.stamp_s) / dt)
    return last.lidar


def _planar_power(step: np.ndarray, n: float) -> np.ndarray:
    """``step`` (its yaw and horizontal translation) taken ``n`` times: the same turn rate and
    speed along the arc, for any real ``n`` (the SE(2) exponential of ``n`` times its log)."""
    theta = yaw_of(step)
    t = np.asarray(step[:2, 3], dtype=np.float64)

    def v(phi: float) -> np.ndarray:  # SE(2)'s left Jacobian: translation of exp((rho, phi)) = v(phi) @ rho
        if abs(phi) < 1e-9:
            return np.eye(2)
        s, c = math.sin(phi), math.cos(phi)
        return np.array([[s, c - 1.0], [1.0 - c, s]]) / phi

    out = yaw_matrix(n * theta)
    out[:2, 3] = v(n * theta) @ (n * np.linalg.solve(v(theta), t))
    return out


def _unverifiable(cfg: Any) -> str:
    """What happens to candidates into a map's keyframes that cannot be verified."""
    if cfg.publish_unverified:
        return "candidates into those keyframes go out unverified (NaN pose, counted in unverified)"
    return "candidates into those keyframes cannot be verified and are not published (publish_unverified: false)"
