"""``mptf simulate`` (synthetic sessions of a procedural town) and ``mptf bench world``."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command()
    def simulate(
        out: Path = typer.Option(..., "--out", help="Output folder; gets session_<k>/ for every session."),
        town_seed: int = typer.Option(0, "--town-seed", help="Seed of the procedural town (same seed, same bytes)."),
        sensor: str = typer.Option("nuscenes", "--sensor", help="Sensor preset: nuscenes (HDL-32E, 20 Hz), kitti (HDL-64E, 10 Hz) or a datasheet LiDAR (vlp16, os1_64, pandar64, ...; docs/sensors.md), 10 Hz."),
        frames: int = typer.Option(300, "--frames", help="Frames per session."),
        sessions: int = typer.Option(1, "--sessions", help="Sessions (drives on different days with scene changes)."),
        first_session: int = typer.Option(0, "--first-session", help="Day of the first session written: session_K .. session_K+sessions-1 (K's route variant and scene changes), so several calls with other sensors, mount heights or speeds fill one town folder."),
        fmt: str = typer.Option("kitti", "--format", help="Output format: kitti (velodyne/*.bin, poses.txt...) or rosbag (rosbag2 MCAP)."),
        route: str = typer.Option("loop", "--route", help="Route: loop (compact, revisits both ways and a lane apart) or tour (random walk)."),
        speed: float = typer.Option(9.5, "--speed", help="Cruise speed in m/s (slower in turns): 9.5 a car in town, 1.5 a walking robot."),
        mount_height: float = typer.Option(None, "--mount-height", help="LiDAR height above the road in m (default: the preset's, 1.8 for a datasheet LiDAR on a car roof; 0.4-0.8 a small ground robot)."),
        stride: int = typer.Option(1, "--stride", help="Keep every n-th scan of the sensor stream (keyframes; stamps stay real)."),
        traffic: bool = typer.Option(True, "--traffic/--no-traffic", help="Moving cars on the streets."),
        motion_distortion: bool = typer.Option(False, "--motion-distortion", help="Fire each column from its own pose during the sweep, uncompensated."),
        yaw_bias: float = typer.Option(0.08, "--odom-yaw-bias", help="Odometry yaw-rate bias in deg/s (rosbag /odom)."),
        scale_error: float = typer.Option(0.01, "--odom-scale-error", help="Odometry scale error on distance, a fraction (rosbag /odom)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing session folders."),
    ) -> None:
        """Simulate drives through a procedural town and write them as KITTI folders or rosbag2 bags.

        Example: mptf simulate --town-seed 7 --sensor nuscenes --frames 400 --sessions 3 --format rosbag --out /tmp/town7

        A town of several sensors: mptf simulate --town-seed 7 --sensor vlp16 --mount-height 0.6 --speed 1.5
        --stride 10 --first-session 3 --out /tmp/town7 (adds session_3, a walking robot's VLP-16)
        """
        import numpy as np
        from tqdm import tqdm

        from mptf_ros.sensors.sensor_config import SensorConfig
        from mptf_ros.world import OdomDrift, Town, WorldError, revisit_pairs, simulate_drive, write_kitti, write_rosbag
        from mptf_ros.world.sensor import WORLD_SENSORS
        from mptf_ros.world.writers import clear_dir

        if fmt not in ("kitti", "rosbag"):
            raise typer.BadParameter(f"--format must be kitti or rosbag, got {fmt!r}")
        if sensor not in WORLD_SENSORS:
            raise typer.BadParameter(f"--sensor must be one of {', '.join(WORLD_SENSORS)}, got {sensor!r}")
        if sessions < 1 or frames < 1 or first_session < 0:
            raise typer.BadParameter("--sessions and --frames must be >= 1, --first-session >= 0")
        cfg = SensorConfig.preset(sensor)
        drift = OdomDrift(yaw_bias, scale_error)
        try:
            town = Town.generate(town_seed)
            with tqdm(total=frames * sessions, unit="scan", desc="simulate") as bar:
                for k in range(first_session, first_session + sessions):
                    target = out / f"session_{k}"
                    if target.exists() and any(target.iterdir()):
                        if not overwrite:
                            raise WorldError(f"{target} exists; pass --overwrite to replace it")
                        clear_dir(target)
                    frs = simulate_drive(town, sensor, frames, session=k, route=route, speed=speed, stride=stride,
                                         traffic=traffic, motion_distortion=motion_distortion,
                                         odom_drift=drift, mount_height=mount_height, progress=bar.update)
                    if fmt == "kitti":
                        write_kitti(target, frs, cfg)
                    else:
                        write_rosbag(target, frs, cfg)
                    pairs = revisit_pairs(np.stack([f.pose for f in frs]), stamps_s=np.array([f.stamp_s for f in frs]))
                    bar.write(f"session_{k}: {len(frs)} scans, {len(pairs)} revisit queries -> {target}")
        except WorldError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from err

    @bench.command("world")
    def bench_world(
        frames: int = typer.Option(20, "--frames", help="Scans timed per preset."),
        town_seed: int = typer.Option(0, "--town-seed", help="Town seed."),
    ) -> None:
        """Scans per second of each preset (with moving traffic) on one thread, town generation
        excluded: the median over places along the loop. Pin to one core with `taskset -c 0`."""
        import time

        import numpy as np

        from mptf_ros.world import LidarModel, Town, drive, scan

        t0 = time.perf_counter()
        town = Town.generate(town_seed)
        gen = time.perf_counter() - t0
        t0 = time.perf_counter()
        scene = town.scene(0)
        build = time.perf_counter() - t0
        typer.echo(f"town generation {gen:.2f} s, scene build {build:.2f} s ({len(scene)} triangles)")
        typer.echo(f"{'preset':<10} {'rays':>8} {'points':>8} {'ms/scan':>9} {'scans/s':>8}")
        for name in ("nuscenes", "kitti"):
            model = LidarModel.preset(name)
            poses, stamps = drive(town, name, frames, stride=10)  # places spread along the loop
            scan(town, scene, model, poses[0], np.random.default_rng(0))  # warm-up
            times, pts = [], []
            for k in range(frames):
                rng = np.random.default_rng(k)
                t = time.perf_counter()
                moving = town.traffic(0, float(stamps[k]), poses[k][:2, 3])
                s = scan(town, scene, model, poses[k], rng, moving)
                times.append(time.perf_counter() - t)
                pts.append(len(s.xyz))
            med = float(np.median(times))
            typer.echo(f"{name:<10} {model.rays:>8} {int(np.median(pts)):>8} {med * 1e3:>9.1f} {1.0 / med:>8.1f}")
