"""The training loop: triplet margin loss over cached inputs, Adam with a step schedule,
checkpoints that resume to the same state, a progress bar and TensorBoard logs, CPU or CUDA
with autocast, several GPUs through ``torchrun`` (DDP).

The paper's schedule is the default (Adam 1e-5, x0.1 every 10 epochs). Frames come from
:class:`~mptf_ros.training.cache.InputCache` objects; which frames are positives and
negatives is :class:`~mptf_ros.training.mining.FramePool`'s business.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.sensors.sensor_config import SensorConfig, beam_geometry
from mptf_ros.training.cache import InputCache
from mptf_ros.training.losses import TripletStats, triplet_margin_loss
from mptf_ros.training.mining import Batch, FramePool, MiningConfig

__all__ = ["TrainConfig", "Trainer", "build_pool", "TrainingError", "trained_sensors"]


class TrainingError(RuntimeError):
    """Training cannot start or continue (bad data, a checkpoint that does not fit)."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper defaults)."""

    epochs: int = 30
    #: steps per epoch; 0 = one pass over the anchors (anchors // batch anchors)
    steps_per_epoch: int = 0
    lr: float = 1e-5
    lr_step_epochs: int = 10
    lr_gamma: float = 0.1
    weight_decay: float = 0.0
    margin: float = 0.5
    #: random yaw per frame: a cyclic shift of both views by any number of columns
    yaw_augment: bool = True
    #: "auto" (fp16 autocast on CUDA, off on CPU), "fp16", "bf16" or "off"
    amp: str = "auto"
    seed: int = 0
    log_every: int = 10
    #: stop after this many optimiser steps in all (0 = no limit), checkpointing first
    max_steps: int = 0
    #: stop after this many minutes of training (0 = no limit), checkpointing first
    max_minutes: float = 0.0
    grad_clip: float = 0.0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.lr <= 0 or self.lr_step_epochs < 1 or not 0 < self.lr_gamma <= 1:
            raise ValueError("need epochs >= 1, lr > 0, lr_step_epochs >= 1 and 0 < lr_gamma <= 1")
        if self.amp not in ("auto", "fp16", "bf16", "off"):
            raise ValueError(f"amp must be auto, fp16, bf16 or off, got {self.amp!r}")
        if self.margin <= 0:
            raise ValueError(f"margin must be positive, got {self.margin}")


def _grid_key(s: SensorConfig) -> tuple[Any, ...]:
    """A projection grid without the intensity units (which stay each LiDAR's own)."""
    return (s.height, s.width, s.fov_up, s.fov_down, s.max_range, s.min_range)


def trained_sensors(caches: list[InputCache]) -> list[dict[str, Any]]:
    """The ``beam_geometry`` of every distinct sensor of the training caches, in order (what a
    model file records as ``trained_sensors``)."""
    out: list[dict[str, Any]] = []
    for c in caches:
        rec = beam_geometry(c.input_sensor)
        if rec not in out:
            out.append(rec)
    return out


def build_pool(caches: list[InputCache], mining: MiningConfig, positive_lists: list[np.ndarray] | None = None) -> FramePool:
    """One :class:`FramePool` over several caches; caches of the same ``world`` share a frame."""
    if not caches:
        raise TrainingError("no training data: give at least one cache")
    grids = {_grid_key(c.sensor) for c in caches}
    if len(grids) > 1:
        names = sorted({f"{c.sensor.name} {c.sensor.height}x{c.sensor.width}" for c in caches})
        raise TrainingError(f"training caches are projected into different grids: {names} (project every sequence "
                            "into the model's geometry: InputCache grid=)")
    world_ids: dict[str, int] = {}
    pos, worlds, seqs, stamps = [], [], [], []
    for k, c in enumerate(caches):
        wid = world_ids.setdefault(c.world, len(world_ids))
        pos.append(c.positions)
        worlds.append(np.full(len(c), wid))
        seqs.append(np.full(len(c), k))
        stamps.append(c.stamps_s)
    try:
        return FramePool(np.concatenate(pos), np.concatenate(worlds), np.concatenate(seqs), np.concatenate(stamps), mining,
                         positive_lists)
    except ValueError as err:  # no positives: the data, not the code (a one-line error in mptf train)
        raise TrainingError(str(err)) from err


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device: str) -> _Dist:
    """Join the ``torchrun`` process group when WORLD_SIZE > 1 (NCCL on CUDA, else Gloo)."""
    import torch
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") and torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
    return _Dist(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", "0")))


def _resolve_device(device: str, dist_info: _Dist) -> str:
    import torch

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainingError(f"device {device!r} requested but CUDA is not available")
        if dist_info.world > 1:
            device = f"cuda:{dist_info.local_rank}"
            torch.cuda.set_device(device)
    elif device != "cpu":
        raise TrainingError(f"unknown device {device!r} (use auto, cpu, cuda or cuda:N)")
    return device


class Trainer:
    """Trains an ``MPTFNet`` on cached inputs.

    ``caches``: training data; ``out_dir``: checkpoints (``last.pt``, ``best.pt``), TensorBoard
    logs (``tb/``) and ``train_config.json``. ``validate`` optionally maps the model to a score
    (higher is better, e.g. Recall@1 on a held-out session) once per epoch; the best epoch is
    kept as ``best.pt``.
    """

    def __init__(
        self,
        model: Any,
        sensor: SensorConfig,
        caches: list[InputCache],
        out_dir: Path,
        cfg: TrainConfig | None = None,
        mining: MiningConfig | None = None,
        device: str = "auto",
        validate: Any = None,
        positive_lists: list[np.ndarray] | None = None,
        progress: bool = True,
        tensorboard: bool = True,
    ) -> None:
        import torch

        self.cfg = cfg or TrainConfig()
        self.mining = mining or MiningConfig()
        self.sensor = sensor
        self.caches = caches
        for c in caches:
            if (c.sensor.height, c.sensor.width) != (sensor.height, sensor.width):
                raise TrainingError(f"cache {c.name} is {c.sensor.height}x{c.sensor.width}, the model's sensor {sensor.height}x{sensor.width}")
            if c.bev_kind != model.config.bev:
                raise TrainingError(f"cache {c.name} holds {c.bev_kind!r} BEVs but the model is configured for {model.config.bev!r}")
        self.pool = build_pool(caches, self.mining, positive_lists)
        self._offsets = np.cumsum([0] + [len(c) for c in caches])
        self.out_dir = Path(out_dir)
        self.dist = _init_distributed(device)
        self.device = _resolve_device(device, self.dist)
        self.progress = progress and self.dist.main
        self.validate = validate
        torch.manual_seed(self.cfg.seed + self.dist.rank)
        self.rng = np.random.default_rng(self.cfg.seed + self.dist.rank)
        self.net = model.to(self.device)
        self.model = self.net
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            if self.device.startswith("cuda"):
                self.net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.net)
                self.model = DistributedDataParallel(self.net, device_ids=[torch.device(self.device).index])
            else:
                self.model = DistributedDataParallel(self.net)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=self.cfg.lr_step_epochs, gamma=self.cfg.lr_gamma)
        amp = self.cfg.amp
        if amp == "auto":
            amp = "fp16" if self.device.startswith("cuda") else "off"
        self.amp_dtype = {"fp16": torch.float16, "bf16": torch.bfloat16}.get(amp)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16 and self.device.startswith("cuda"))
        self.epoch = 0  # epochs completed
        self.step = 0  # optimiser steps taken
        self.best: float = -math.inf
        self.history: list[dict[str, float]] = []
        #: the sensors a resumed checkpoint was trained on before (beam_geometry records)
        self.earlier_sensors: list[dict[str, Any]] = []
        self._writer = None
        self._tensorboard = tensorboard and self.dist.main
        self._stop = False

    # ----- data -----------------------------------------------------------------------------
    def steps_per_epoch(self) -> int:
        if self.cfg.steps_per_epoch > 0:
            return self.cfg.steps_per_epoch
        return max(1, len(self.pool.anchor_ids) // (self.mining.anchors * self.dist.world))

    def load(self, frames: np.ndarray, shifts: np.ndarray | None = None) -> tuple[Any, Any]:
        """Input tensors of global frame ids, each shifted cyclically by ``shifts`` columns."""
        import torch

        h, w = self.sensor.height, self.sensor.width
        riv = np.empty((len(frames), 2, h, w), dtype=np.float32)
        bev = np.empty((len(frames), 4, h, w), dtype=np.float32)
        which = np.searchsorted(self._offsets, frames, side="right") - 1
        for k, (f, c) in enumerate(zip(frames, which)):
            local = int(f - self._offsets[c])
            cache = self.caches[c]
            r, b = cache.riv[local], cache.bev[local]
            if shifts is not None and shifts[k]:
                r = np.roll(r, int(shifts[k]), axis=-1)
                b = np.roll(b, int(shifts[k]), axis=-1)
            riv[k] = r
            bev[k] = b
        return torch.from_numpy(riv).to(self.device), torch.from_numpy(bev).to(self.device)

    def sample(self) -> tuple[Batch, np.ndarray | None]:
        batch = self.pool.sample(self.rng)
        shifts = self.rng.integers(0, self.sensor.width, size=len(batch.frames)) if self.cfg.yaw_augment else None
        return batch, shifts

    # ----- optimisation ---------------------------------------------------------------------
    def loss(self, batch: Batch, shifts: np.ndarray | None = None) -> tuple[Any, TripletStats]:
        """Loss of one batch with the current weights (train mode, with gradients)."""
        import torch

        riv, bev = self.load(batch.frames, shifts)
        dev_type = "cuda" if self.device.startswith("cuda") else "cpu"
        with torch.autocast(dev_type, dtype=self.amp_dtype or torch.float32, enabled=self.amp_dtype is not None):
            desc = self.model(riv, bev)
        t = lambda a, dt=torch.long: torch.as_tensor(a, dtype=dt, device=desc.device)  # noqa: E731
        return triplet_margin_loss(desc.float(), t(batch.anchor), t(batch.pos), t(batch.neg_mask, torch.bool), self.cfg.margin)

    def train_step(self, batch: Batch, shifts: np.ndarray | None = None) -> TripletStats:
        """One optimiser step on ``batch``."""
        import torch

        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        loss, stats = self.loss(batch, shifts)
        if not torch.isfinite(loss):
            raise TrainingError(f"non-finite loss {float(loss)} at step {self.step}")
        self.scaler.scale(loss).backward()
        if self.cfg.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.step += 1
        return stats

    # ----- checkpoints ----------------------------------------------------------------------
    def state_extra(self) -> dict[str, Any]:
        import torch

        return {
            "step": self.step,
            "best": self.best if math.isfinite(self.best) else None,
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "np_rng": json.dumps(self.rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
            "train_config": json.dumps(asdict(self.cfg)),
            "mining_config": json.dumps(asdict(self.mining)),
            "history": json.dumps(self.history),
            "trained_sensors": json.dumps(self.trained_sensors()),
        }

    def trained_sensors(self) -> list[dict[str, Any]]:
        """Every sensor the weights were trained on: those of the caches, and before a resume
        those the checkpoint recorded (``beam_geometry`` records)."""
        out = list(self.earlier_sensors)
        return out + [r for r in trained_sensors(self.caches) if r not in out]

    def save(self, path: Path) -> Path:
        """Checkpoint with everything ``resume`` needs (weights, optimiser, schedule, RNGs)."""
        from mptf_ros.model import save_checkpoint

        return save_checkpoint(path, self.net, self.sensor, self.optimizer, self.epoch, self.state_extra())

    def resume(self, path: Path, keep_schedule: bool = True) -> None:
        """Continue from a checkpoint written by :meth:`save`: the same weights, optimiser
        moments, schedule, counters and random streams. ``keep_schedule=False`` applies this
        trainer's ``lr`` / ``lr_step_epochs`` / ``lr_gamma`` from the resumed epoch on instead
        of the checkpoint's schedule."""
        import torch

        from mptf_ros.model import load_checkpoint

        ckpt = load_checkpoint(path)
        if ckpt["model_config"] != self.net.config:
            raise TrainingError(f"{path}: model config {ckpt['model_config']} differs from the one being trained {self.net.config}")
        self.net.load_state_dict(ckpt["state_dict"])
        if ckpt["optimizer"] is not None:
            self.optimizer.load_state_dict(ckpt["optimizer"])
        extra = ckpt["extra"]
        self.epoch = ckpt["epoch"]
        self.step = int(extra.get("step", 0))
        self.best = extra["best"] if extra.get("best") is not None else -math.inf
        if "scheduler" in extra:
            self.scheduler.load_state_dict(extra["scheduler"])
        if "scaler" in extra:
            self.scaler.load_state_dict(extra["scaler"])
        if "np_rng" in extra:
            self.rng.bit_generator.state = json.loads(extra["np_rng"])
        if "torch_rng" in extra:
            torch.set_rng_state(extra["torch_rng"])
        self.history = json.loads(extra.get("history", "[]"))
        self.earlier_sensors = json.loads(extra.get("trained_sensors", "[]"))  # the data before a resume
        if not keep_schedule:
            self.scheduler.step_size = self.cfg.lr_step_epochs
            self.scheduler.gamma = self.cfg.lr_gamma
            self.scheduler.base_lrs = [self.cfg.lr for _ in self.optimizer.param_groups]
            lr = self.cfg.lr * self.cfg.lr_gamma ** (self.epoch // self.cfg.lr_step_epochs)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
                group["initial_lr"] = self.cfg.lr
            self.scheduler._last_lr = [lr for _ in self.optimizer.param_groups]
        # Optimiser state tensors follow the model to its device.
        for state in self.optimizer.state.values():
            for k, v in state.items():
                if torch.is_tensor(v) and k != "step":
                    state[k] = v.to(self.device)

    # ----- the loop -------------------------------------------------------------------------
    def _log(self, tag: str, value: float, step: int) -> None:
        if not self._tensorboard:
            return
        if self._writer is None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard not installed: keep training, log to stdout only
                self._tensorboard = False
                return
            self._writer = SummaryWriter(str(self.out_dir / "tb"))
        self._writer.add_scalar(tag, value, step)

    def _on_signal(self, signum: int, frame: Any) -> None:  # noqa: ARG002
        self._stop = True

    def fit(self) -> list[dict[str, float]]:
        """Train until ``epochs`` (or ``max_steps`` / ``max_minutes``); checkpoint every epoch to
        ``last.pt``; SIGTERM / SIGINT finish the current step and checkpoint before stopping."""
        import torch

        if self.dist.main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "train_config.json").write_text(
                json.dumps({"train": asdict(self.cfg), "mining": asdict(self.mining),
                            "model": self.net.config.to_dict(), "sensor": self.sensor.to_dict(),
                            "caches": [c.name for c in self.caches], "device": self.device}, indent=2)
            )
        old = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                old[sig] = signal.signal(sig, self._on_signal)
            except ValueError:  # not the main thread
                pass
        self._stop = False
        start = time.monotonic()
        steps = self.steps_per_epoch()
        try:
            while self.epoch < self.cfg.epochs and not self._stop:
                bar = range(steps)
                if self.progress:
                    from tqdm import tqdm

                    bar = tqdm(bar, desc=f"epoch {self.epoch + 1}/{self.cfg.epochs}", unit="step", leave=False)
                sums = {"loss": 0.0, "active": 0.0, "d_pos": 0.0, "d_neg": 0.0}
                done = 0
                for _ in bar:
                    batch, shifts = self.sample()
                    st = self.train_step(batch, shifts)
                    done += 1
                    for k in sums:
                        sums[k] += float(getattr(st, k))
                    if self.step % self.cfg.log_every == 0:
                        self._log("train/loss", st.loss, self.step)
                        self._log("train/active_triplets", st.active, self.step)
                        self._log("train/d_pos", st.d_pos, self.step)
                        self._log("train/d_neg", st.d_neg, self.step)
                        self._log("train/lr", self.optimizer.param_groups[0]["lr"], self.step)
                    if self.progress and hasattr(bar, "set_postfix"):
                        bar.set_postfix(loss=f"{st.loss:.3f}", act=st.active)
                    out_of_time = self.cfg.max_minutes > 0 and (time.monotonic() - start) > 60 * self.cfg.max_minutes
                    out_of_steps = self.cfg.max_steps > 0 and self.step >= self.cfg.max_steps
                    if self._stop or out_of_time or out_of_steps:
                        self._stop = True
                        break
                full_epoch = done == steps
                record = {k: v / max(done, 1) for k, v in sums.items()}
                record.update(epoch=self.epoch + (1 if full_epoch else 0), step=self.step,
                              lr=self.optimizer.param_groups[0]["lr"], minutes=(time.monotonic() - start) / 60)
                if full_epoch:
                    self.epoch += 1
                    self.scheduler.step()
                if self.validate is not None and self.dist.main:
                    self.net.eval()
                    with torch.no_grad():
                        score = float(self.validate(self.net))
                    record["val"] = score
                    self._log("val/score", score, self.step)
                self.history.append(record)
                if self.dist.main:
                    print(json.dumps(record), flush=True)
                    self._log("epoch/loss", record["loss"], self.step)
                    improved = "val" in record and record["val"] > self.best
                    if improved:
                        self.best = record["val"]
                    self.save(self.out_dir / "last.pt")
                    if improved:
                        self.save(self.out_dir / "best.pt")
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)
            if self._writer is not None:
                self._writer.flush()
        return self.history
