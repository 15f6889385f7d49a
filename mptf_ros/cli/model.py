"""``mptf export`` (checkpoint -> TorchScript model file) and ``mptf bench model``."""

from __future__ import annotations

from pathlib import Path

import typer

from mptf_ros.datasets.real_scans import SHARED_DATA

NUSCENES_SCAN = "nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command("export")
    def export(
        checkpoint: Path = typer.Argument(..., help="Training checkpoint (written by save_checkpoint / mptf train)."),
        out: Path = typer.Argument(..., help="TorchScript model file to write (atomic)."),
        half: bool = typer.Option(False, "--half", help="Store fp16 weights (half the size; load_model casts back to fp32)."),
        distance_threshold: float | None = typer.Option(None, "--distance-threshold", help="Descriptor distance under which a match is accepted with this file (the node's default distance_threshold in place of 0.8; choose it on validation drives)."),
    ) -> None:
        """Export a checkpoint as a TorchScript model file that carries its sensor and model configs,
        and the sensors it was trained on (the checkpoint's ``trained_sensors``: the file serves
        every sensor within their envelope).

        Example: mptf export runs/shipped/best.ckpt models/mptf_nuscenes.pt --half
        """
        from mptf_ros.model import export_torchscript, load_checkpoint, load_model, model_from_checkpoint
        from mptf_ros.model.export import checkpoint_trained_sensors

        try:
            model, sensor = model_from_checkpoint(checkpoint)
            trained = checkpoint_trained_sensors(load_checkpoint(checkpoint)["extra"])
            export_torchscript(model, out, sensor, half=half, trained_sensors=trained, distance_threshold=distance_threshold)
            loaded = load_model(out, "cpu", sensor=sensor)
        except ValueError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(1) from err
        size = out.stat().st_size / 2**20
        serves = f"{len(trained)} trained sensors" if trained else "its own geometry only"
        typer.echo(f"wrote {out} ({size:.1f} MB, {'fp16' if half else 'fp32'}, grid {sensor.name}, serves {serves}, "
                   f"sha256 {loaded.sha256[:16]})")

    @bench.command("model")
    def bench_model(
        configs: str = typer.Option("small,shipped,paper", help="Comma-separated configs: small, shipped, paper."),
        sensor: str = typer.Option("nuscenes", help="Sensor preset (nuscenes: 32 rows, kitti: 64 rows, nclt)."),
        repeats: int = typer.Option(20, help="Timed forwards per case (the median is reported)."),
        threads: str = typer.Option("1,2", help="Comma-separated CPU thread counts to time."),
        model: Path = typer.Option(None, help="Also measure the yaw robustness of this model file."),
        data: Path = typer.Option(SHARED_DATA, help="Folder of the real scans (../shared/data)."),
        json_out: Path = typer.Option(None, "--json", help="Also write the numbers to this JSON file."),
        device: str = typer.Option("auto", help="auto: CPU latency, and CUDA latency when present; cpu; cuda: the GPU table only."),
    ) -> None:
        """Parameters, MACs, median ms per scan (eager and TorchScript, CPU threads, CUDA when
        present), memory, and the descriptor's cosine similarity under yaw rotation of a real scan.

        Example: mptf bench model --configs paper --threads 2 --repeats 30
        Example: mptf bench model --configs paper --device cuda --repeats 100
        """
        import json

        from mptf_ros.bench.model import run_model_bench
        from mptf_ros.bench.timing import cuda_missing
        from mptf_ros.sensors.pointcloud import load_scan
        from mptf_ros.sensors.sensor_config import SensorConfig

        if device not in ("auto", "cpu", "cuda"):
            raise typer.BadParameter(f"unknown device {device!r}; choose auto, cpu or cuda")
        missing = cuda_missing(device)
        if missing:
            typer.echo(missing, err=True)
            raise typer.Exit(1)
        cfg = SensorConfig.preset(sensor)
        names = [c.strip() for c in configs.split(",") if c.strip()]
        for name in names:
            if name not in ("small", "shipped", "paper"):
                raise typer.BadParameter(f"unknown config {name!r}; choose small, shipped or paper")
        scan = None
        others = {}
        if sensor == "kitti":
            frames = {k: data / "kitti00" / "velodyne" / f"{k:06d}.bin" for k in (0, 5, 15)}
            if frames[0].exists():
                c = load_scan(frames[0], "kitti")
                scan = (c.xyz, c.intensity)
                for k, label in ((5, "4.3 m away"), (15, "12.9 m away")):
                    if frames[k].exists():
                        o = load_scan(frames[k], "kitti")
                        others[label] = (o.xyz, o.intensity)
        else:
            path = data / NUSCENES_SCAN
            if path.exists():
                c = load_scan(path, "nuscenes")
                scan = (c.xyz, c.intensity)
            other = data / "kitti00" / "velodyne" / "000000.bin"
            if other.exists():
                o = load_scan(other, "kitti")
                # KITTI reflectance is in [0, 1]; scale to the preset's units so only the place differs.
                others["other place"] = (o.xyz, o.intensity * cfg.intensity_max)
        results = run_model_bench(
            names, cfg, scan, others, repeats, [int(t) for t in threads.split(",")], model, echo=typer.echo, device=device
        )
        if json_out is not None:
            json_out.write_text(json.dumps(results, indent=2, default=str))
            typer.echo(f"wrote {json_out}")
