"""``mptf replay``, ``mptf demo`` and ``mptf bench pipeline``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

DEMO_TOWN_SEED = 7
DEMO_FRAMES = 300
#: keep every 10th scan of the 20 Hz stream: 0.5 s and about 4 m between frames
DEMO_STRIDE = 10


def register(app: typer.Typer, bench: typer.Typer) -> None:
    app.command(name="replay")(replay_cmd)
    app.command(name="demo")(demo_cmd)
    bench.command("pipeline")(bench_pipeline_cmd)
    bench.command("live")(bench_live_cmd)
    bench.command("fault-drive")(bench_fault_drive_cmd)
    bench.command("kills")(bench_kills_cmd)
    bench.command("relocalise")(bench_relocalise_cmd)


def _config(config: Path | None, descriptor: str | None, model: Path | None, sensor: str | None):  # noqa: ANN202
    from mptf_ros.config import load_config

    overrides = {}
    if model is not None:
        overrides.update(descriptor="mptf", model_path=str(model))
    if descriptor is not None:
        overrides["descriptor"] = descriptor
    if sensor is not None:
        overrides["sensor"] = sensor
    return load_config(config, **overrides)


def replay_cmd(
    bag: Path = typer.Argument(..., help="rosbag2 folder or file (.mcap, .db3) or ROS 1 .bag"),
    out: Path = typer.Option(Path("replay_out"), "--out", help="results folder (created)"),
    model: Path | None = typer.Option(None, "--model", help="TorchScript MPTF model (implies --descriptor mptf)"),
    descriptor: str | None = typer.Option(None, "--descriptor", help="mptf | scan_context (default: the config's)"),
    topic: str | None = typer.Option(None, "--topic", help="PointCloud2 topic (default: the bag's only one)"),
    odom_topic: str | None = typer.Option(None, "--odom-topic", help="nav_msgs/Odometry topic for poses"),
    gt_topic: str | None = typer.Option(None, "--gt-topic", help="ground-truth Odometry topic (default: /ground_truth if present)"),
    config: Path | None = typer.Option(None, "--config", help="YAML config (config/place_recognizer.yaml or a results config.yaml)"),
    sensor: str | None = typer.Option(None, "--sensor", help="sensor preset: nuscenes | kitti | nclt"),
    output_bag: bool = typer.Option(False, "--output-bag", help="also write OUT/candidates_bag with /mptf/loop_candidates"),
    radius: float = typer.Option(9.0, "--radius", help="metres: a top-1 match this close to the query is a true loop"),
    map_bag: Path | None = typer.Option(None, "--map-bag", help="localization mode: the bag the map was made from; "
                                           "its ground truth grades the matches (precision, recall, pose error)"),
    rate: float | None = typer.Option(None, "--rate", help="hand the clouds over at this multiple of the bag's pace "
                                         "through the node's live pipeline (drops, latency); default: every cloud in turn"),
    initial_pose: str | None = typer.Option(None, "--initial-pose", help="localization: where the robot starts in the "
                                             "map, x,y,z,roll,pitch,yaw (as the node's initial_pose_topic), or 'truth' "
                                             "(with --map-bag: the first cloud's ground truth in the map frame)"),
    verbose: bool = typer.Option(False, "--verbose", help="on an error, the traceback too (else one line)"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
) -> None:
    """Replay a bag through the place recognizer and write candidates.csv, summary.json,
    trajectory.png and config.yaml.

    Examples:

      mptf replay demo_out/demo_bag --descriptor scan_context --out replay_out

      mptf replay drive.mcap --model models/mptf_synthetic.pt --odom-topic /odom --output-bag

      mptf replay drive.mcap --rate 1   # as the live node would see it: dropped clouds, latency
    """
    from mptf_ros.descriptors.base import DescriptorError
    from mptf_ros.replay import ReplayError, replay

    try:
        cfg = _config(config, descriptor, model, sensor)
        result = replay(bag, cfg, out, topic, odom_topic, gt_topic, output_bag, radius, progress, rate=rate,
                        log=typer.echo, map_bag=map_bag, initial_pose=initial_pose)
    except (DescriptorError, ReplayError, ValueError, OSError) as err:
        if verbose:
            raise
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from err
    print_summary(result.summary, typer.echo)
    typer.echo(f"results in {out}/ (candidates.csv, summary.json, config.yaml"
               + (", trajectory.png" if "plot" in result.summary else "") + ")")


def demo_cmd(
    out: Path = typer.Option(Path("demo_out"), "--out", help="folder for the demo bag (cached) and the results"),
    frames: int = typer.Option(DEMO_FRAMES, "--frames", help="frames of the synthetic drive"),
    descriptor: str | None = typer.Option(None, "--descriptor", help="mptf | scan_context (default: mptf when the shipped model exists)"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars"),
) -> None:
    """Build a synthetic demo bag (cached in OUT/demo_bag), replay it with the shipped model
    (Scan Context when no model is shipped) and print the loop closures against the truth.

    Example:

      mptf demo --out demo_out
    """
    from mptf_ros.config import RecognizerConfig
    from mptf_ros.model.shipped import shipped_model_path
    from mptf_ros.replay import replay

    bag = out / "demo_bag"
    if not (bag / "metadata.yaml").exists():
        typer.echo(f"building the synthetic demo bag ({frames} frames, town seed {DEMO_TOWN_SEED}) in {bag} ...")
        _build_demo_bag(bag, frames)
    else:
        typer.echo(f"using the cached demo bag {bag}")
    if descriptor is None:
        descriptor = "mptf" if shipped_model_path().is_file() else "scan_context"
        if descriptor == "scan_context":
            typer.echo(f"no shipped model at {shipped_model_path()}: using the training-free Scan Context descriptor")
    cfg = RecognizerConfig(descriptor=descriptor, sensor="nuscenes", odom_topic="/odom")
    result = replay(bag, cfg, out / "results", odom_topic="/odom", gt_topic="/ground_truth", progress=progress)
    summary = result.summary
    print_summary(summary, typer.echo)
    seen = set()
    typer.echo("loop closures (top-1; distance to the ground truth match):")
    rows = {k: (s, p) for k, s, p in result.keyframes}
    shown = 0
    for c in result.candidates:
        q, m = int(c.query_id), int(c.match_id)
        if q in seen:
            continue
        seen.add(q)
        gap = float(((rows[q][1] - rows[m][1]) ** 2).sum() ** 0.5) if q in rows and m in rows else float("nan")
        if shown < 15:
            typer.echo(f"  keyframe {q:4d} @ {c.query_stamp:8.2f} s -> {m:4d} @ {c.match_stamp:8.2f} s  "
                       f"distance {c.distance:.3f}  yaw {c.yaw:+.2f} rad  {gap:5.1f} m apart  "
                       f"{'TRUE' if gap <= 9.0 else 'FALSE'}")
        shown += 1
    if shown > 15:
        typer.echo(f"  ... and {shown - 15} more in {out / 'results' / 'candidates.csv'}")
    if "plot" in summary:
        typer.echo(f"plot: {summary['plot']}")


def demo_frames(frames: int = DEMO_FRAMES) -> list:
    """The simulated frames of the demo drive (deterministic)."""
    from mptf_ros.world import Town, simulate_drive

    return simulate_drive(Town.generate(DEMO_TOWN_SEED), sensor="nuscenes", frames=frames, session=0, stride=DEMO_STRIDE)


def _build_demo_bag(bag: Path, frames: int) -> None:
    import shutil

    from mptf_ros.sensors.sensor_config import SensorConfig
    from mptf_ros.world import write_rosbag

    drive = demo_frames(frames)
    bag.parent.mkdir(parents=True, exist_ok=True)
    tmp = bag.with_name(bag.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    write_rosbag(tmp, drive, SensorConfig.nuscenes())
    tmp.rename(bag)  # only a complete bag is ever cached


def bench_pipeline_cmd(
    keyframes: int = typer.Option(60, "--keyframes", help="keyframes timed per descriptor"),
    database: int = typer.Option(2000, "--database", help="entries in the database before timing"),
    descriptors: str = typer.Option("scan_context,mptf", "--descriptors", help="comma-separated descriptors"),
    model: Path | None = typer.Option(None, "--model", help="TorchScript model (default: the paper config, untrained, exported to a temp file)"),
    device: str = typer.Option("cpu", "--device", help="torch device for mptf: cpu (numpy views) | cuda[:N] (the device pipeline: torch views, network, descriptor back)"),
    icp: bool = typer.Option(False, "--icp/--no-icp", help="include GICP verification of candidates"),
    network: str = typer.Option("paper", "--network", help="size of the untrained mptf network timed without --model: paper | shipped | small"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (the node's cpu_threads; 0: torch's default)"),
) -> None:
    """Per-keyframe milliseconds end to end (decode, projections, descriptor, query, insert),
    median and p95, for each descriptor, on the real nuScenes scan when ../shared/data has it.

    Example:

      mptf bench pipeline --keyframes 60

      mptf bench pipeline --device cuda --descriptors mptf
    """
    from mptf_ros.bench.pipeline import run_pipeline_bench
    from mptf_ros.bench.timing import cuda_missing

    missing = cuda_missing(device)
    if missing:
        typer.echo(missing, err=True)
        raise typer.Exit(1)
    run_pipeline_bench(keyframes, database, [d.strip() for d in descriptors.split(",") if d.strip()],
                       model, device, icp, echo=typer.echo, network=network, cpu_threads=threads)


def bench_live_cmd(
    bag: Path = typer.Argument(..., help="rosbag2 folder or file with /ground_truth (e.g. from mptf simulate --format rosbag)"),
    rate: float = typer.Option(1.0, "--rate", help="multiple of the bag's pace the clouds are played at"),
    model: Path | None = typer.Option(None, "--model", help="TorchScript MPTF model (implies --descriptor mptf)"),
    descriptor: str | None = typer.Option(None, "--descriptor", help="mptf | scan_context (default: the config's)"),
    config: Path | None = typer.Option(None, "--config", help="YAML config of the node"),
    sensor: str | None = typer.Option(None, "--sensor", help="sensor preset"),
    out: Path | None = typer.Option(None, "--out", help="folder for live_summary.json and node.log"),
    radius: float = typer.Option(9.0, "--radius", help="metres: a top-1 match this close to the query is a true loop"),
    map_bag: Path | None = typer.Option(None, "--map-bag", help="localisation: the bag the config's database_path "
                                           "was mapped from (mode: localization), graded against both ground truths"),
) -> None:
    """Start the place_recognizer node, play the bag's clouds (and its odometry, when the config
    sets odom_topic) to it at --rate over DDS, and
    grade what it publishes against the bag's ground truth (dropped clouds count as misses);
    with --map-bag, a localisation in the config's map, graded like `mptf replay --map-bag`.
    Needs the ROS 2 wheels (make install); run it where DDS may talk (here: inside
    `unshare -rn` with loopback up, as make test does).

    Example:

      mptf bench live /tmp/town/session_0 --rate 1 --out live_out

      mptf bench live /tmp/town/session_1 --config loc.yaml --map-bag /tmp/town/session_0
    """
    from mptf_ros.bench.live import run_live_bench

    try:
        cfg = _config(config, descriptor, model, sensor)
        run_live_bench(bag, cfg, rate=rate, radius=radius, out=out, echo=typer.echo, map_bag=map_bag)
    except (ValueError, RuntimeError, OSError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from err


def print_summary(summary: dict[str, Any], echo: Any = print) -> None:
    """The few lines a user reads after a replay."""
    echo(f"{summary['descriptor']}: {summary['clouds']} clouds, {summary['keyframes']} keyframes, "
         f"{summary['candidates']} candidates on {summary['keyframes_with_candidates']} keyframes "
         f"(skipped: {summary['skipped_sparse']} sparse, {summary['skipped_degenerate']} degenerate, "
         f"{summary['malformed_clouds']} malformed, {summary['failed_clouds']} failed)")
    if summary.get("keyframe_ms_median") is not None:
        echo(f"per keyframe: {summary['keyframe_ms_median']:.1f} ms median, {summary['keyframe_ms_p95']:.1f} ms p95 "
             f"(critical path {summary['critical_path_ms_median']:.1f} / {summary['critical_path_ms_p95']:.1f} ms)")
    if summary.get("rate") is not None:
        lat = summary.get("latency_ms_median")
        echo(f"at {summary['rate']:g}x the bag's pace: {summary['dropped']} clouds dropped, "
             f"{summary['verification_dropped']} keyframes' candidates dropped unverified, "
             f"{summary['published_unverified']} published unverified; candidate latency "
             + ("n/a" if lat is None else f"{lat:.0f} ms median, {summary['latency_ms_p95']:.0f} ms p95"))
    ev = summary.get("evaluation")
    if ev:
        fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        revisits = ev.get("keyframes_with_revisit", ev.get("queries_with_revisit"))
        echo(f"against {ev['poses_from']} (true within {ev['radius_m']:g} m): top-1 precision {fmt(ev['precision'])}, "
             f"recall {fmt(ev['recall'])} ({ev['true_positives']} true, {ev['false_positives']} false, "
             f"{revisits} keyframes with a revisit)")
        if ev.get("map_pose_translation_error_median_m") is not None:
            echo(f"map poses ({ev['map_poses']}, map_poses.tum): translation error {ev['map_pose_translation_error_median_m']:.2f} m "
                 f"median, {ev['map_pose_translation_error_p95_m']:.2f} m p95; yaw {ev['map_pose_yaw_error_median_deg']:.2f} deg "
                 f"median; covariances positive definite: {ev['map_pose_covariances_positive_definite']}")
        if ev.get("translation_error_median_m") is not None:
            echo(f"verified poses of the true matches ({ev['true_with_pose']}): translation error "
                 f"{ev['translation_error_median_m']:.2f} m median, {ev['translation_error_p95_m']:.2f} m p95; rotation "
                 f"{ev['rotation_error_median_deg']:.2f} deg median")
    elif ev is None and summary.get("ground_truth_topic") is None and summary.get("odom_topic") is None:
        echo("no poses in the bag (give --odom-topic or --gt-topic): precision and recall not computed")
    if summary.get("database_saved"):
        echo(f"map saved to {summary['database_saved']} ({summary['database_size']} keyframes)")


def bench_fault_drive_cmd(
    src: Path = typer.Argument(..., help="rosbag2 folder of a drive"),
    dst: Path = typer.Argument(..., help="rosbag2 folder to write (replaced if it exists)"),
    every: int = typer.Option(25, "--every", help="replace every n-th cloud by a degenerate one"),
    topic: str = typer.Option("/points", "--topic", help="the PointCloud2 topic"),
) -> None:
    """Copy a drive with every n-th cloud degenerate (a covered LiDAR, points at the origin,
    points beyond the range), to replay beside the original (docs/failure-behaviour.md).

    Example: mptf bench fault-drive /tmp/town/session_0 /tmp/town_faults --every 25
    """
    from mptf_ros.bench.fault_drive import write_fault_drive

    if every < 1:
        raise typer.BadParameter("--every must be >= 1")
    n = write_fault_drive(src, dst, every, topic)
    typer.echo(f"{dst}: {n} clouds replaced by degenerate ones (every {every}th)")


def bench_kills_cmd(
    map_bag: Path = typer.Argument(..., help="rosbag2 drive the node maps (with /ground_truth)"),
    next_bag: Path = typer.Argument(..., help="the next session in the same place, localised in each map left"),
    kills: int = typer.Option(200, "--kills", help="trials: a fresh map, a random stop at a random instant"),
    seed: int = typer.Option(0, "--seed", help="seed of the stops and instants"),
    rate: float = typer.Option(4.0, "--rate", help="the drive played at this multiple of the bag's pace"),
    save_every: int = typer.Option(10, "--save-every", help="save_every_n_keyframes of the mapping node"),
    config: Path | None = typer.Option(None, "--config", help="YAML config of the node (descriptor, sensor, ...)"),
    out: Path = typer.Option(Path("kills_out"), "--out", help="work folder: the map, kills.json"),
) -> None:
    """Kill a mapping node at random instants (SIGKILL, SIGINT, SIGTERM; to the node or its
    process group) and check the map it leaves: loads, every keyframe with its cloud, and the
    next session localised in it with verified poses (docs/failure-behaviour.md).

    Example: unshare -rn sh -c 'ip link set lo up && ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST mptf bench kills /tmp/k/session_0 /tmp/k/session_1 --kills 200'
    """
    from mptf_ros.bench.kills import run_kill_bench

    cfg = _config(config, None, None, None)
    summary = run_kill_bench(map_bag, next_bag, cfg, kills=kills, seed=seed, rate=rate, save_every=save_every, out=out,
                             echo=typer.echo)
    if summary["broken"] or summary["localisation"]["unverified_published"]:
        raise typer.Exit(1)


def bench_relocalise_cmd(
    map_path: Path = typer.Argument(..., help="a saved map (.mptfdb with its clouds), e.g. from mptf slam --save-map"),
    bag: Path = typer.Argument(..., help="rosbag2 drive in the mapped place (with /ground_truth for metres)"),
    starts: int = typer.Option(20, "--starts", help="random start clouds"),
    seed: int = typer.Option(0, "--seed", help="seed of the starts"),
    map_bag: Path | None = typer.Option(None, "--map-bag", help="the bag the map was made from: grades the first fix's pose"),
    config: Path | None = typer.Option(None, "--config", help="YAML config (mode localization and its defaults when absent)"),
    out: Path = typer.Option(Path("relocalise_out"), "--out", help="results folder: relocalise.json"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
) -> None:
    """Time to first fix: start the drive at random clouds and report, per start, the seconds
    and metres until the first verified map pose, and its error against the ground truth.

    Example: mptf bench relocalise town.mptfdb day2/ --map-bag day1/ --starts 20
    """
    from mptf_ros.bench.relocalise import run_relocalise_bench
    from mptf_ros.config import load_config

    cfg = load_config(config, mode="localization")
    run_relocalise_bench(map_path, bag, cfg, starts=starts, seed=seed, map_bag=map_bag, out=out, progress=progress,
                         echo=typer.echo)
