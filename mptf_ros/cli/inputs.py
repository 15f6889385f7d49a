"""``mptf show`` (the network's six input channels as one PNG) and ``mptf bench preprocess``."""

from __future__ import annotations

from pathlib import Path

import typer

from mptf_ros.datasets.real_scans import SHARED_DATA

SCAN_FORMAT_HELP = "Scan file format: kitti | nuscenes | nclt."


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command()
    def show(
        scan: Path = typer.Argument(..., help="Scan file (.bin) to render.", exists=True, dir_okay=False),
        fmt: str = typer.Option("", "--format", help=SCAN_FORMAT_HELP + " Default: guessed from the path."),
        sensor: str = typer.Option("", help="Sensor preset (nuscenes | kitti | nclt). Default: the format's own."),
        out: Path = typer.Option(Path("input_views.png"), help="PNG to write."),
    ) -> None:
        """Render what the network sees: RIV range and intensity, and the four NDT-BEV channels.

        Example: mptf show ../shared/data/kitti00/velodyne/000000.bin --out kitti_views.png
        """
        from mptf_ros.descriptors.pictures import render_input_views
        from mptf_ros.sensors.pointcloud import load_scan
        from mptf_ros.sensors.sensor_config import SensorConfig

        fmt = fmt or guess_format(scan)
        cfg = SensorConfig.preset(sensor or fmt)
        cloud = load_scan(scan, fmt)
        render_input_views(cloud.xyz, cloud.intensity, cfg, out, title=f"{scan.name} ({cfg.name}, {len(cloud):,} points)")
        typer.echo(f"wrote {out}")

    @bench.command("preprocess")
    def bench_preprocess(
        repeats: int = typer.Option(30, help="Timed runs per case (the median is reported)."),
        data: Path = typer.Option(SHARED_DATA, help="Folder of the real scans."),
        device: str = typer.Option("cpu", help="cpu: numpy and torch views on the CPU; cuda[:N]: the torch views on that GPU too."),
    ) -> None:
        """Median ms of range_image, ndt_bev and both (input_views) on one CPU thread: the numpy
        views, the torch views on the CPU, and with --device cuda the torch views on the GPU
        (synchronised; p95, from host arrays, peak GPU memory), the implementations taking turns.

        Real scans from ../shared/data when present, and generated clouds of 30k, 120k, 300k points.
        Example: mptf bench preprocess --repeats 50 --device cuda
        """
        from mptf_ros.bench.preprocess import run_preprocess_bench
        from mptf_ros.bench.timing import cuda_missing

        missing = cuda_missing(device)
        if missing:
            typer.echo(missing, err=True)
            raise typer.Exit(1)
        run_preprocess_bench(data, repeats, echo=typer.echo, device=device)


def guess_format(path: Path) -> str:
    text = str(path).lower()
    for fmt in ("nuscenes", "nclt", "kitti"):
        if fmt in text:
            return fmt
    if "lidar_top" in text or text.endswith(".pcd.bin"):
        return "nuscenes"
    raise typer.BadParameter(f"cannot guess the format of {path}; pass --format kitti|nuscenes|nclt")
