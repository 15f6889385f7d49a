"""``mptf slam``: odometry (a bag topic or KISS-ICP), loop closures, a robust pose graph, a map."""

from __future__ import annotations

from pathlib import Path

import typer

from mptf_ros.mapping.slam import SlamSettings

_DEFAULT = SlamSettings()


def register(app: typer.Typer, bench: typer.Typer) -> None:
    app.command(name="slam")(slam_cmd)


def slam_cmd(
    bags: list[Path] = typer.Argument(..., help="rosbag2 folders or files (.mcap, .db3) or ROS 1 .bag; several: sessions mapped into one graph"),
    out: Path = typer.Option(Path("slam_out"), "--out", help="results folder (created)"),
    odom_topic: str | None = typer.Option(None, "--odom-topic", help="nav_msgs/Odometry topic; default: KISS-ICP odometry on the clouds"),
    topic: str | None = typer.Option(None, "--topic", help="PointCloud2 topic (default: the bag's only one)"),
    gt_topic: str | None = typer.Option(None, "--gt-topic", help="ground-truth Odometry topic (default: /ground_truth if present)"),
    model: Path | None = typer.Option(None, "--model", help="TorchScript MPTF model (implies --descriptor mptf)"),
    descriptor: str | None = typer.Option(None, "--descriptor", help="mptf | scan_context (default: the config's)"),
    config: Path | None = typer.Option(None, "--config", help="recognizer YAML config (config/place_recognizer.yaml or a results config.yaml)"),
    sensor: str | None = typer.Option(None, "--sensor", help="sensor preset: nuscenes | kitti | nclt"),
    keyframe_distance: float = typer.Option(_DEFAULT.keyframe_distance, "--keyframe-distance", help="metres between keyframes (when the config sets none)"),
    map_voxel: float = typer.Option(_DEFAULT.map_voxel, "--map-voxel", help="metres; voxel of map.ply"),
    robust: str = typer.Option(_DEFAULT.robust, "--robust", help="loop factor kernel: cauchy | huber | geman_mcclure | tukey | gnc | none"),
    session_loops: int = typer.Option(_DEFAULT.session_loops, "--session-loops", help="agreeing loops needed to place a further session"),
    keyframe_edges: str = typer.Option(",".join(map(str, _DEFAULT.keyframe_edges)), "--keyframe-edges",
                                       help="GICP from each keyframe to the keyframes this many before it, as graph edges; none: odometry only"),
    deskew: bool = typer.Option(_DEFAULT.deskew, "--deskew/--no-deskew", help="KISS-ICP: deskew with per-point times (time, t, timestamp)"),
    threads: int = typer.Option(_DEFAULT.odometry_threads, "--threads", help="KISS-ICP threads; 0: all cores"),
    save_map: Path | None = typer.Option(None, "--save-map", help="also write a localisation map (FILE.mptfdb and its keyframe "
                                         "clouds) with the optimised keyframe poses in the map frame, for mode: localization"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
    verbose: bool = typer.Option(False, "--verbose", help="on an error, the traceback too (else one line)"),
) -> None:
    """Map a bag: odometry (--odom-topic, else KISS-ICP on the clouds), keyframes by distance,
    verified loop closures from the place recognizer, a GTSAM pose graph under a robust kernel.
    Writes odometry.tum, optimized.tum (and .kitti), loops.csv, map.ply, trajectory.png,
    config.yaml and summary.json (evo APE/RPE against /ground_truth when the bag has it).

    Examples:

      mptf slam drive.mcap --out slam_out               # KISS-ICP, shipped model

      mptf slam drive.mcap --odom-topic /odom --descriptor scan_context

      mptf slam day1/ day2/ day3/ --out town_map        # three sessions, one map

      mptf slam drive.mcap --keyframe-edges none        # odometry and loops only

      mptf slam day1.mcap --save-map town.mptfdb        # then: place_recognizer -p mode:=localization -p database_path:=town.mptfdb

      evo_ape tum slam_out/ground_truth.tum slam_out/optimized.tum -a
    """
    from mptf_ros.cli.replay import _config
    from mptf_ros.descriptors.base import DescriptorError
    from mptf_ros.mapping.odometry import OdometryError
    from mptf_ros.mapping.slam import SlamError, slam
    from mptf_ros.replay import ReplayError

    try:
        cfg = _config(config, descriptor, model, sensor)
        gaps = () if keyframe_edges.strip().lower() in ("", "none", "0") else tuple(int(g) for g in keyframe_edges.split(","))
        settings = SlamSettings(keyframe_distance=keyframe_distance, map_voxel=map_voxel, robust=robust,
                                session_loops=session_loops, deskew=deskew, odometry_threads=threads, keyframe_edges=gaps)
        result = slam(bags, cfg, out, settings, topic, odom_topic, gt_topic, progress, save_map=save_map)
    except (DescriptorError, ReplayError, SlamError, OdometryError, ValueError, OSError) as err:
        if verbose:
            raise
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    s = result.summary
    for warning in s["odometry_warnings"]:
        typer.echo(f"warning: {warning}", err=True)
    loops = s["loops"]
    typer.echo(f"{s['keyframes']} keyframes in {len(s['sessions'])} session(s), {s['keyframe_edges']['edges']} keyframe "
               f"edges, {loops['verified_candidates_used']} verified loops, {loops['kept_by_robust_kernel']} kept by the "
               f"{robust} kernel"
               + (f" ({loops['false_kept']} of them false in the ground truth)" if "false_kept" in loops else ""))
    for k, sess in enumerate(s["sessions"]):
        if not sess["placed"]:
            typer.echo(f"session {k} ({sess['bag']}) is not in the map: too few agreeing loops into earlier sessions "
                       f"({sess.get('placement', {})})")
    ev = s.get("evaluation")
    if ev:
        if "optimized" in ev:
            typer.echo(f"APE (aligned, RMSE): odometry {ev['odometry']['ape_rmse_m']:.3f} m -> optimised "
                       f"{ev['optimized']['ape_rmse_m']:.3f} m")
        elif ev.get("optimized_all_sessions"):
            typer.echo(f"APE (aligned, RMSE): odometry {ev['odometry_rms_of_sessions_ape_rmse_m']:.3f} m (each session "
                       f"aligned alone) -> optimised {ev['optimized_all_sessions']['ape_rmse_m']:.3f} m (one alignment)")
    if s.get("saved_map"):
        m = s["saved_map"]
        typer.echo(f"localisation map {m['path']}: {m['keyframes']} keyframes (clouds of {m['clouds']}), optimised poses")
    typer.echo(f"results in {out}/ ({', '.join(s['files'])})")
