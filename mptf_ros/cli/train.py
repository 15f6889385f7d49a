"""``mptf train`` and ``mptf evaluate``."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import typer

MODEL_CONFIGS = ("paper", "shipped", "small")
DATASET_NAMES = ("synthetic", "kitti", "nuscenes", "nclt", "rosbag")


def _parse_kv(items: list[str] | None) -> dict[str, Any]:
    """``key=value`` pairs; values parsed as JSON where they can be (numbers, lists, true)."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"expected key=value, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _synthetic_roots(roots: list[Path]) -> list[Path]:
    """Town roots: a folder with session_<k>/ children, or a folder of such folders."""
    found: list[Path] = []
    for r in roots:
        if any(p.name.startswith("session_") for p in r.iterdir()) if r.is_dir() else False:
            found.append(r)
        elif r.is_dir():
            kids = sorted(p for p in r.iterdir() if p.is_dir() and any(q.name.startswith("session_") for q in p.iterdir()))
            if not kids:
                raise typer.BadParameter(f"{r} holds no session_<k> folders (write them with `mptf simulate --format kitti`)")
            found.extend(kids)
        else:
            raise typer.BadParameter(f"{r} is not a folder")
    return found


def _training_sequences(dataset: str, roots: list[Path], dataset_args: dict[str, Any]) -> list[tuple[Any, str]]:
    """(Sequence, world id) pairs to train on; sequences sharing a world id share a frame."""
    from mptf_ros.datasets.base import DatasetError

    pairs: list[tuple[Any, str]] = []
    try:
        if dataset == "synthetic":
            from mptf_ros.datasets.synthetic import read_synthetic

            for root in _synthetic_roots(roots):
                pairs.extend((s, str(root.resolve())) for s in read_synthetic(root))
            return pairs
        import numpy as np

        from mptf_ros.datasets.base import Sequence
        from mptf_ros.datasets.registry import load_dataset

        # Train on exactly the frames the requested splits use (the LCPR train split of the
        # Boston drive, not its test part): per sequence, the union of database and query frames.
        seen: dict[int, tuple[Any, Path, set[int]]] = {}
        for root in roots:
            for split in load_dataset(dataset, root, **dataset_args):
                for seq, idx in ((split.database, split.db_idx), (split.queries, split.q_idx)):
                    entry = seen.setdefault(id(seq), (seq, root, set()))
                    entry[2].update(int(i) for i in idx)
        for seq, root, used in seen.values():
            world = seq.meta.get("world")
            if world is None:
                # Sessions of NCLT (and a folder of bags) share a map frame; a KITTI sequence or a
                # nuScenes location is its own frame unless the reader says otherwise.
                world = str(root) if dataset in ("nclt", "rosbag") else seq.meta.get("location", seq.name)
            idx = np.array(sorted(used), dtype=np.int64)
            if len(idx) < len(seq):
                seq = Sequence(name=f"{seq.name}[{len(idx)}]", sensor=seq.sensor, poses=seq.poses[idx],
                               stamps_s=seq.stamps_s[idx], load=lambda i, s=seq, ix=idx: s.load(int(ix[i])),
                               meta={**seq.meta, "frame_ids": idx})
            pairs.append((seq, str(world)))
    except DatasetError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from err
    return pairs


def _initial_weights(path: Path, sensor: Any, requested: Any) -> tuple[dict[str, Any], Any]:
    """``mptf train --init-weights``: the file's plain weights and the network config to train,
    the file's with the training sensor's rows and width. ``requested`` (from --model-config /
    --model-arg, or None) must describe the same network apart from the rows."""
    from dataclasses import replace

    from mptf_ros.model import ModelFileError, network_weights

    try:
        state, cfg, _ = network_weights(path)
    except ModelFileError as err:
        typer.echo(f"error: --init-weights: {err}", err=True)
        raise typer.Exit(2) from err
    try:
        cfg = replace(cfg, rows=sensor.height, width=sensor.width)
    except ValueError as err:
        raise typer.BadParameter(f"--init-weights {path}: its network does not take {sensor.height}x{sensor.width} inputs: {err}") from err
    if requested is not None and requested != cfg:
        diffs = ", ".join(f"{k} {v} vs {getattr(cfg, k)}" for k, v in requested.to_dict().items() if v != cfg.to_dict()[k])
        raise typer.BadParameter(f"--init-weights {path} holds another network than --model-config/--model-arg ask for ({diffs})")
    return state, cfg


def _model_grid(geometry: str | None, init_weights: Path | None, first: Any) -> Any:
    """``mptf train``'s projection grid: the ``--geometry`` preset, else the ``--init-weights``
    file's grid, else the first sequence's sensor."""
    from mptf_ros.model import ModelFileError, network_weights
    from mptf_ros.sensors.sensor_config import SENSOR_PRESETS, SensorConfig, read_sensor_yaml

    if geometry is not None:
        try:
            return SensorConfig.preset(geometry) if geometry in SENSOR_PRESETS else read_sensor_yaml(geometry)
        except ValueError as err:
            raise typer.BadParameter(f"--geometry: {err} (give a sensor preset or a sensor.yaml)") from err
    if init_weights is not None:
        try:
            return network_weights(init_weights)[2]
        except ModelFileError as err:
            typer.echo(f"error: --init-weights: {err}", err=True)
            raise typer.Exit(2) from err
    return first


def _evaluate_route_drive(drive_path: Path, out: Path, config: Path | None, model: Path | None, descriptor: str | None,
                          sensor: str | None, device: str, closures: Path | None, threads: int, progress: bool) -> None:
    """``mptf evaluate --route-drive``: run (or read) the closures of one drive and grade them."""
    from mptf_ros.config import load_config
    from mptf_ros.config_files import render_yaml
    from mptf_ros.evaluation.route_drive import (
        evaluate_route_drive,
        format_grade,
        grade_closures,
        open_route_drive,
        read_closures_csv,
        write_closures_csv,
    )

    if model is not None and descriptor is not None:
        raise typer.BadParameter("give at most one of --model and --descriptor")
    if threads > 0:
        import torch

        torch.set_num_threads(threads)
    out.mkdir(parents=True, exist_ok=True)
    try:
        cfg = load_config(config)
        drive = open_route_drive(drive_path, cfg.intensity_field or None)
        overrides: dict[str, Any] = {"sensor": sensor or drive.sensor or cfg.sensor}
        if model is not None:
            overrides.update(descriptor="mptf", model_path=str(model))
        if descriptor is not None:
            overrides["descriptor"] = descriptor
        if device != "cpu" or config is None:
            overrides["device"] = device
        cfg = cfg.replace(**overrides)
        if closures is not None:
            poses, stamps = [], []
            for cloud, _, gt in drive.frames():
                poses.append(gt)
                stamps.append(cloud.stamp_s)
            import numpy as np

            grade = grade_closures(np.stack(poses), np.asarray(stamps), read_closures_csv(closures))
            result = {"system": str(closures), "drive": str(drive_path), **grade}
        else:
            run = evaluate_route_drive(drive, cfg, progress=progress)
            write_closures_csv(out / "closures.csv", run.closures, run.stamps_s)
            (out / "config.yaml").write_text(render_yaml(cfg, ros=False))
            result = {"system": run.stats["descriptor"], "drive": str(drive_path), "recognizer": run.stats, **run.grade}
    except ValueError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from err
    (out / "route_drive.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    for line in format_grade(result, str(result["system"])):
        typer.echo(line)
    typer.echo(f"results in {out}")


def register(app: typer.Typer, bench: typer.Typer) -> None:  # noqa: ARG001
    @app.command()
    def train(
        dataset: str = typer.Option("synthetic", "--dataset", help=f"Training data: {', '.join(DATASET_NAMES)}."),
        root: list[Path] = typer.Option(..., "--root", help="Dataset root; repeat for several (synthetic: a town folder with session_<k>/, or a folder of towns)."),
        out: Path = typer.Option(..., "--out", help="Run folder: last.pt, best.pt, train_config.json, tb/ (TensorBoard)."),
        model_config: str | None = typer.Option(None, "--model-config", help="Network size: paper (35.8M parameters, the default), shipped (the CPU-trained mid-size one) or small (tests); with --init-weights, the file's network."),
        model_arg: list[str] | None = typer.Option(None, "--model-arg", help="key=value override of the ModelConfig (e.g. clusters=32, bev=standard, fusion_scales=2); repeatable."),
        cache: Path | None = typer.Option(None, "--cache", help="Input cache folder (default OUT/../cache): range images and BEVs computed once."),
        val_root: Path | None = typer.Option(None, "--val-root", help="Synthetic town held out for validation (session 0 database, session 1 queries); best.pt keeps the best epoch."),
        val_step: int = typer.Option(2, "--val-step", help="Use every n-th validation frame (database and queries)."),
        epochs: int = typer.Option(30, "--epochs", help="Epochs (paper: 30 with x0.1 every 10)."),
        steps_per_epoch: int = typer.Option(0, "--steps-per-epoch", help="Optimiser steps per epoch; 0 = anchors / batch anchors."),
        lr: float = typer.Option(1e-5, "--lr", help="Adam learning rate (paper: 1e-5)."),
        lr_step: int = typer.Option(10, "--lr-step", help="Multiply the learning rate by --lr-gamma every this many epochs."),
        lr_gamma: float = typer.Option(0.1, "--lr-gamma", help="Learning-rate decay factor."),
        margin: float = typer.Option(0.5, "--margin", help="Triplet margin (L2 distance of unit descriptors)."),
        anchors: int = typer.Option(8, "--anchors", help="Anchors per batch."),
        positives: int = typer.Option(2, "--positives", help="Sampled positives per anchor (the hardest one in descriptor space is used)."),
        extra_negatives: int = typer.Option(8, "--extra-negatives", help="Random extra frames per batch (negatives of every anchor they are far from)."),
        pos_radius: float = typer.Option(9.0, "--pos-radius", help="Positives within this many metres (paper: 9)."),
        neg_radius: float = typer.Option(18.0, "--neg-radius", help="Negatives beyond this many metres (paper: 18)."),
        min_gap_s: float = typer.Option(0.0, "--min-gap-s", help="Positives from the anchor's own drive must be this many seconds apart (0 keeps neighbours)."),
        one_world: bool = typer.Option(True, "--one-world/--mix-worlds", help="Draw each batch from one world (town, location), so negatives are other places of it."),
        positive_rule: str = typer.Option("auto", "--positive-rule", help="distance, overlap (OverlapNet range-image overlap > --overlap) or auto (overlap for kitti/nclt)."),
        overlap: float = typer.Option(0.3, "--overlap", help="Overlap threshold of the overlap rule (paper: 0.3)."),
        yaw_augment: bool = typer.Option(True, "--yaw-augment/--no-yaw-augment", help="Random yaw per frame (cyclic column shift of both views)."),
        amp: str = typer.Option("auto", "--amp", help="Autocast: auto (fp16 on CUDA, off on CPU), fp16, bf16 or off."),
        device: str = typer.Option("auto", "--device", help="auto, cpu, cuda or cuda:N (torchrun sets one GPU per process)."),
        threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch default)."),
        seed: int = typer.Option(0, "--seed", help="Random seed (weights, batches, augmentation)."),
        geometry: str | None = typer.Option(None, "--geometry", help="The model's projection grid, a sensor preset (e.g. nuscenes: 32 rows, +10.67..-30.67 deg) or a sensor.yaml: every sequence, whatever its LiDAR, is projected into it with its own intensity units; default the --init-weights file's grid, else the first sequence's sensor."),
        init_weights: Path | None = typer.Option(None, "--init-weights", help="Start from the weights of this model file (mptf export, e.g. a shipped model) or checkpoint instead of random ones: its network (its whitening left out; learn a new one with mptf whiten), with the training data's rows (convolutions and attention do not depend on them); a fresh optimiser and schedule. --resume wins when its checkpoint exists."),
        resume: str | None = typer.Option(None, "--resume", help="Checkpoint to continue from, or 'auto' for OUT/last.pt when it exists."),
        new_schedule: bool = typer.Option(False, "--new-schedule", help="With --resume: apply --lr/--lr-step/--lr-gamma from the resumed epoch on instead of the checkpoint's schedule."),
        max_minutes: float = typer.Option(0.0, "--max-minutes", help="Stop (and checkpoint) after this many minutes; 0 = no limit."),
        max_steps: int = typer.Option(0, "--max-steps", help="Stop (and checkpoint) after this many optimiser steps; 0 = no limit."),
        dataset_arg: list[str] | None = typer.Option(None, "--dataset-arg", help="key=value passed to the dataset loader (e.g. seq=05, splits=[\"bs_train\"]); repeatable."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars."),
    ) -> None:
        """Train MPTF-Net with the paper's triplet loss (Adam, step schedule), on CPU or CUDA;
        several GPUs with torchrun.

        Examples:

          mptf simulate --town-seed 1 --frames 400 --sessions 3 --out /tmp/towns/t1

          mptf train --dataset synthetic --root /tmp/towns --out runs/synth --model-config shipped

          torchrun --nproc_per_node 4 -m mptf_ros.cli.main train --dataset kitti --root KITTI --out runs/kitti --device cuda
        """
        import numpy as np
        import torch

        from mptf_ros.model import ModelConfig, MPTFNet
        from mptf_ros.training import (
            InputCache,
            MiningConfig,
            TrainConfig,
            Trainer,
            TrainingError,
            overlap_positive_lists,
        )

        if dataset not in DATASET_NAMES:
            raise typer.BadParameter(f"--dataset must be one of {DATASET_NAMES}, got {dataset!r}")
        if model_config is not None and model_config not in MODEL_CONFIGS:
            raise typer.BadParameter(f"--model-config must be one of {MODEL_CONFIGS}, got {model_config!r}")
        if positive_rule not in ("auto", "distance", "overlap"):
            raise typer.BadParameter(f"--positive-rule must be auto, distance or overlap, got {positive_rule!r}")
        if threads > 0:
            torch.set_num_threads(threads)
        rule = positive_rule if positive_rule != "auto" else ("overlap" if dataset in ("kitti", "nclt") else "distance")
        try:
            train_cfg = TrainConfig(epochs=epochs, steps_per_epoch=steps_per_epoch, lr=lr, lr_step_epochs=lr_step,
                                    lr_gamma=lr_gamma, margin=margin, yaw_augment=yaw_augment, amp=amp, seed=seed,
                                    max_minutes=max_minutes, max_steps=max_steps)
            mining = MiningConfig(anchors=anchors, positives=positives, extra_negatives=extra_negatives,
                                  pos_radius=pos_radius, neg_radius=neg_radius, min_gap_s=min_gap_s, one_world=one_world)
        except ValueError as err:
            raise typer.BadParameter(str(err)) from err
        seqs = _training_sequences(dataset, list(root), _parse_kv(dataset_arg))
        if not seqs:
            typer.echo("error: no training sequences found", err=True)
            raise typer.Exit(2)
        sensor = _model_grid(geometry, init_weights, seqs[0][0].sensor)
        try:
            cfg = getattr(ModelConfig, model_config or "paper")(rows=sensor.height, width=sensor.width, **_parse_kv(model_arg))
        except (TypeError, ValueError) as err:
            raise typer.BadParameter(f"--model-arg: {err}") from err
        init_state = None
        if init_weights is not None:
            init_state, cfg = _initial_weights(init_weights, sensor, cfg if model_config or model_arg else None)
            model_config = model_config or "from --init-weights"
        typer.echo(f"projection grid {sensor.name} ({sensor.height} x {sensor.width}, {sensor.fov_up:+g}..{sensor.fov_down:+g} "
                   f"deg); sensors of the data: {', '.join(sorted({s.sensor.name for s, _ in seqs}))}")
        cache_root = cache or (out.parent / "cache")
        # Under torchrun, rank 0 builds the caches and the other ranks wait for them.
        rank = int(os.environ.get("RANK", "0"))
        wait_s = 6 * 3600.0 if rank > 0 else 0.0
        caches = [InputCache.open_or_build(s, cache_root, bev=cfg.bev, world=w, progress=progress and rank == 0, wait_s=wait_s,
                                           grid=sensor) for s, w in seqs]
        positive_lists = None
        if rule == "overlap":
            lists: list[np.ndarray] = []
            offset = 0
            for (s, _), c in zip(seqs, caches):
                path = c.folder / f"overlap_pos_{overlap:.3f}.npz"
                if path.exists():
                    with np.load(path) as z:
                        local = [z[str(i)] for i in range(len(c))]
                else:
                    local = overlap_positive_lists(lambda i, s=s: s[i].xyz, s.poses, s.sensor, threshold=overlap, progress=progress)
                    np.savez_compressed(path, **{str(i): v for i, v in enumerate(local)})
                lists.extend(v + offset for v in local)
                offset += len(c)
            positive_lists = lists
        validate = None
        if val_root is not None:
            from mptf_ros.datasets.synthetic import read_synthetic
            from mptf_ros.evaluation.evaluate import cache_recall_at_1

            vseqs = read_synthetic(val_root)
            if len(vseqs) < 2:
                raise typer.BadParameter(f"--val-root {val_root} needs two sessions")
            vdb, vq = (InputCache.open_or_build(s, cache_root, bev=cfg.bev, progress=progress, wait_s=wait_s, grid=sensor)
                       for s in vseqs[:2])

            def validate(net: Any) -> float:
                dev = next(net.parameters()).device
                return cache_recall_at_1(net, vdb, vq, radius=pos_radius, db_step=val_step, q_step=val_step, device=str(dev))

        model = MPTFNet(cfg)
        if init_state is not None:
            model.load_state_dict(init_state)
            typer.echo(f"initial weights from {init_weights}")
        try:
            trainer = Trainer(model, sensor, caches, out, train_cfg, mining, device=device, validate=validate,
                              positive_lists=positive_lists, progress=progress)
            if resume:
                path = out / "last.pt" if resume == "auto" else Path(resume)
                if path.exists():
                    trainer.resume(path, keep_schedule=not new_schedule)
                    typer.echo(f"resumed from {path} at epoch {trainer.epoch}, step {trainer.step}")
                elif resume != "auto":
                    raise typer.BadParameter(f"--resume {path} does not exist")
            n_params = sum(p.numel() for p in model.parameters())
            if rank == 0:
                typer.echo(f"training {model_config} ({n_params / 1e6:.2f}M parameters) on {len(trainer.pool)} frames "
                           f"({len(trainer.pool.anchor_ids)} anchors) from {len(caches)} sequences, device {trainer.device}, "
                           f"{trainer.steps_per_epoch()} steps per epoch")
            trainer.fit()
        except TrainingError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(1) from err
        if rank == 0:
            typer.echo(f"checkpoints in {out} (last.pt{', best.pt' if (out / 'best.pt').exists() else ''}); "
                       f"export with: mptf export {out / 'last.pt'} model.pt")

    @app.command()
    def whiten(
        checkpoint: Path = typer.Argument(..., help="Training checkpoint (mptf train's last.pt or best.pt) or an exported model file: its network, whatever whitening it ends with replaced."),
        out: Path = typer.Option(..., "--out", help="Checkpoint to write: the same network ending with the learned whitening."),
        dataset: str = typer.Option("synthetic", "--dataset", help=f"Data to learn it from (the training data): {', '.join(DATASET_NAMES)}."),
        root: list[Path] = typer.Option(..., "--root", help="Dataset root; repeat for several (as for mptf train)."),
        cache: Path | None = typer.Option(None, "--cache", help="Input cache folder (mptf train's, so nothing is projected again)."),
        radius: float = typer.Option(3.0, "--radius", help="Frames this close (m) count as the same place."),
        min_gap_s: float = typer.Option(3.0, "--min-gap-s", help="Pairs from one drive must be this many seconds apart."),
        shrinkage: float = typer.Option(0.01, "--shrinkage", help="Regularisation of the same-place covariance (fraction of its mean eigenvalue)."),
        step: int = typer.Option(1, "--step", help="Describe every n-th frame only."),
        batch: int = typer.Option(16, "--batch", help="Frames per forward pass."),
        device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
        threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch default)."),
        dataset_arg: list[str] | None = typer.Option(None, "--dataset-arg", help="key=value passed to the dataset loader; repeatable."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar."),
    ) -> None:
        """Learn the descriptor whitening from the training data; write a checkpoint ending with it.

        The whitening (Radenovic et al. 2018) comes from same-place pairs of the training
        frames; it is a fixed linear map, so yaw invariance is kept. Export the new checkpoint
        with mptf export.

        Examples:

          mptf whiten runs/synth/last.pt --root /tmp/towns --cache runs/cache --out runs/synth/whitened.pt

          mptf export runs/synth/whitened.pt models/mptf_synthetic.pt --half

          mptf whiten models/mptf_synthetic.pt --root /tmp/mixed_towns --out runs/xsensor.pt   (a shipped file whitened anew)
        """
        import numpy as np
        import torch
        from tqdm import tqdm

        from mptf_ros.model import MPTFNet, ModelFileError, network_weights, save_checkpoint
        from mptf_ros.model.export import recorded_trained_sensors
        from mptf_ros.training import InputCache, MiningConfig, TrainingError, build_pool
        from mptf_ros.training.whitening import learn_whitening, whiten_network, whitening_pairs

        if step < 1 or radius <= 0:
            raise typer.BadParameter("--step must be >= 1 and --radius positive")
        if threads > 0:
            torch.set_num_threads(threads)
        try:
            # The plain network (network_weights leaves a whitening out), so a whitened
            # checkpoint or a shipped file is whitened anew, not twice.
            state, config, sensor = network_weights(checkpoint)
            trained = recorded_trained_sensors(checkpoint)
        except ModelFileError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from err
        net = MPTFNet(config)
        net.load_state_dict(state)
        seqs = _training_sequences(dataset, list(root), _parse_kv(dataset_arg))
        if not seqs:
            typer.echo("error: no sequences found", err=True)
            raise typer.Exit(2)
        cache_root = cache or (out.parent / "cache")
        caches = [InputCache.open_or_build(s, cache_root, bev=net.config.bev, world=w, progress=progress, grid=sensor)
                  for s, w in seqs]
        try:
            pool = build_pool(caches, MiningConfig(pos_radius=radius, neg_radius=max(18.0, 2 * radius), min_gap_s=min_gap_s))
        except (ValueError, TrainingError) as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from err
        keep = np.zeros(len(pool), bool)
        keep[::step] = True
        pairs = whitening_pairs(pool, radius)
        pairs = pairs[keep[pairs[:, 0]] & keep[pairs[:, 1]]]
        row = np.cumsum(keep) - 1  # pool frame -> row of the described frames
        dev = torch.device(device)
        net = net.to(dev).eval()
        feats = []
        offsets = np.cumsum([0] + [len(c) for c in caches])
        with torch.no_grad(), tqdm(total=int(keep.sum()), desc="describe", unit="frame", disable=not progress) as bar:
            for c, first in zip(caches, offsets[:-1]):
                ids = np.flatnonzero(keep[first:first + len(c)])
                for s in range(0, len(ids), batch):
                    r, b = c.inputs(ids[s:s + batch])
                    feats.append(net(torch.from_numpy(r).to(dev), torch.from_numpy(b).to(dev)).float().cpu().numpy())
                    bar.update(len(ids[s:s + batch]))
        x = np.concatenate(feats)
        try:
            mean, proj = learn_whitening(x, row[pairs], shrinkage)
        except ValueError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from err
        ckpt_extra = {"whitening": json.dumps({"source": str(checkpoint), "frames": int(len(x)), "pairs": int(len(pairs)),
                                               "radius_m": radius, "shrinkage": shrinkage, "dataset": dataset})}
        if trained is not None:  # what the network was trained on, for mptf export
            ckpt_extra["trained_sensors"] = json.dumps(trained)
        save_checkpoint(out, whiten_network(net.cpu(), mean, proj), sensor, extra=ckpt_extra)
        typer.echo(f"learned the whitening from {len(x)} frames and {len(pairs)} same-place pairs; wrote {out}")
        typer.echo(f"export with: mptf export {out} model.pt")

    @app.command()
    def evaluate(
        dataset: str | None = typer.Option(None, "--dataset", help=f"Protocol: {', '.join(DATASET_NAMES)} (not with --route-drive)."),
        root: Path | None = typer.Option(None, "--root", help="Dataset root (synthetic: what `mptf simulate --format kitti` wrote)."),
        out: Path = typer.Option(..., "--out", help="Results folder: metrics.json, config.json, queries.npz, plots (route drive: route_drive.json, closures.csv, config.yaml)."),
        route_drive: Path | None = typer.Option(None, "--route-drive", help="The in-session loop-closure protocol on one drive with ground truth: a KITTI-format session folder or a bag with /ground_truth; every frame queries its past beyond 30 s through the recognizer, graded at 9 m and 5 m per heading."),
        config: Path | None = typer.Option(None, "--config", help="With --route-drive: the recognizer's YAML config (as the node and mptf replay read it); --model/--descriptor/--sensor override it."),
        sensor: str | None = typer.Option(None, "--sensor", help="With --route-drive: the sensor preset (default: the drive's sensor.yaml, else the config's)."),
        closures: Path | None = typer.Option(None, "--closures", help="With --route-drive: grade another system's closures (CSV with query_frame, match_frame) instead of running the recognizer."),
        model: Path | None = typer.Option(None, "--model", help="Exported MPTF model file (TorchScript)."),
        descriptor: str | None = typer.Option(None, "--descriptor", help="Training-free descriptor instead of --model: scan_context."),
        yaw: float = typer.Option(0.0, "--yaw", help="Rotate every query scan by this many degrees about z first."),
        yaw_sweep: str | None = typer.Option(None, "--yaw-sweep", help="Also Recall@1 at these query yaws, e.g. '0,45,90,180' (the rotation study plot)."),
        device: str = typer.Option("cpu", "--device", help="Device of the model: cpu or cuda."),
        batch: int = typer.Option(16, "--batch", help="Scans per forward pass."),
        exhaustive: bool = typer.Option(False, "--exhaustive", help="Scan Context: compare every database frame exactly (the paper's protocol) instead of the node's ring-key prefilter."),
        top_k: int = typer.Option(25, "--top-k", help="Candidates retrieved per query (Recall@N for N up to this)."),
        descriptor_cache: Path | None = typer.Option(None, "--descriptor-cache", help="Folder caching descriptors across runs (the database is described once for several --yaw)."),
        dataset_arg: list[str] | None = typer.Option(None, "--dataset-arg", help="key=value passed to the dataset loader (e.g. seq=00, gap_frames=100); repeatable."),
        threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch default)."),
        plots: bool = typer.Option(True, "--plots/--no-plots", help="Write the plots."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars."),
    ) -> None:
        """Evaluate a model file or Scan Context: Recall@1/5/10/20, max F1 and PR AUC, overall,
        per split and per query category (synthetic), plus plots.

        Examples:

          mptf evaluate --dataset synthetic --root /tmp/town1001 --model models/mptf_synthetic.pt --out results/mptf

          mptf evaluate --dataset synthetic --root /tmp/town1001 --descriptor scan_context --out results/sc --yaw 180

          mptf evaluate --dataset kitti --root KITTI/sequences/.. --dataset-arg seq=00 --model kitti.pt --out results/k00

          mptf evaluate --route-drive /tmp/rd/tour3101/session_0 --out results/tour3101
        """
        if route_drive is not None:
            if dataset is not None or root is not None:
                raise typer.BadParameter("--route-drive takes no --dataset/--root (the drive is the dataset)")
            _evaluate_route_drive(route_drive, out, config, model, descriptor, sensor, device, closures, threads, progress)
            return
        if dataset is None or root is None:
            raise typer.BadParameter("give --dataset and --root (or --route-drive DRIVE)")
        from types import SimpleNamespace

        from mptf_ros.datasets.base import DatasetError
        from mptf_ros.datasets.registry import load_dataset
        from mptf_ros.descriptors import make_descriptor
        from mptf_ros.descriptors.base import DescriptorError
        from mptf_ros.evaluation.evaluate import (
            SplitRanker,
            DescriptorStore,
            evaluate_split,
            report,
            write_results,
        )

        if dataset not in DATASET_NAMES:
            raise typer.BadParameter(f"--dataset must be one of {DATASET_NAMES}, got {dataset!r}")
        if (model is None) == (descriptor is None):
            raise typer.BadParameter("give exactly one of --model PATH and --descriptor scan_context")
        if descriptor is not None and descriptor != "scan_context":
            raise typer.BadParameter(f"--descriptor must be scan_context, got {descriptor!r}")
        if top_k < 20:
            raise typer.BadParameter("--top-k must be at least 20 (Recall@20 is reported)")
        if threads > 0:
            import torch

            torch.set_num_threads(threads)
        sweep = [float(v) for v in yaw_sweep.split(",")] if yaw_sweep else []
        try:
            splits = load_dataset(dataset, root, **_parse_kv(dataset_arg))
        except DatasetError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from err
        empty = [s.name for s in splits if len(s.q_idx) == 0 or len(s.db_idx) == 0]
        for name in empty:
            typer.echo(f"warning: split {name} has no query with a database frame within its radius; skipped", err=True)
        splits = [s for s in splits if s.name not in empty]
        if not splits:
            typer.echo(f"error: {root}: the {dataset} protocol gave no split with queries", err=True)
            raise typer.Exit(2)
        sensor = splits[0].queries.sensor
        try:  # the descriptor the node runs, with the dataset's sensor
            descriptor = make_descriptor(SimpleNamespace(descriptor=descriptor or "mptf", model_path=str(model or ""),
                                                   device=device, sensor=sensor, cpu_threads=threads))
        except DescriptorError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from err
        desc = SplitRanker(descriptor, exhaustive=exhaustive, batch=batch)
        store = DescriptorStore(descriptor_cache)
        synthetic = dataset == "synthetic"
        drop = all(s.causal_gap_frames is None for s in splits)
        kw = dict(k=top_k, store=store, categories=synthetic, progress=progress)
        results = [evaluate_split(s, desc, yaw_deg=yaw, **kw) for s in splits]
        metrics = report(results, drop_without_positive=drop)
        study: dict[str, float] = {}
        for y in sweep:
            rs = results if y == yaw else [evaluate_split(s, desc, yaw_deg=y, **kw) for s in splits]
            study[f"{y:g}"] = report(rs, drop_without_positive=drop)["recall@1"]
        if study:
            metrics["yaw_study_recall@1"] = study
        metrics.update(dataset=dataset, descriptor=desc.name, yaw_deg=yaw)
        config = {
            "command": " ".join(sys.argv),
            "dataset": dataset,
            "root": str(root),
            "dataset_args": _parse_kv(dataset_arg),
            "descriptor": desc.name,
            "model": str(model) if model else None,
            "model_sha256": descriptor.model_sha256 or None,
            "model_config": descriptor.model.config.to_dict() if model else None,
            "ranking": "exhaustive" if exhaustive and descriptor.name == "scan_context" else "as the node queries",
            "sensor": sensor.to_dict(),
            "yaw_deg": yaw,
            "yaw_sweep": sweep,
            "top_k": top_k,
            "splits": [{"name": s.name, "database": len(s.db_idx), "queries": len(s.q_idx),
                        "positive_radius": s.positive_radius, "causal_gap_frames": s.causal_gap_frames} for s in splits],
            "queries_without_positive_left_out": drop,
        }
        write_results(out, metrics, results, config, plots=plots, yaw_study={float(k): v for k, v in study.items()} or None)
        typer.echo(json.dumps({k: metrics[k] for k in ("recall@1", "recall@5", "recall@10", "recall@20", "max_f1", "auc", "queries")}, default=float))
        for c in ("same_direction", "opposite_direction", "lateral_offset"):
            if c in metrics:
                typer.echo(f"{c}: recall@1 {metrics[c].get('recall@1', float('nan')):.4f} over {metrics[c].get('queries', 0)} queries")
        typer.echo(f"results in {out}")
