"""Hyper-parameters of MPTF-Net as one frozen, serialisable dataclass."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

__all__ = ["ModelConfig", "BEV_KINDS", "ATTENTION_KINDS", "FUSION_SCALES"]

BEV_KINDS = ("ndt", "standard")
ATTENTION_KINDS = ("cross", "self")
FUSION_SCALES = (4, 2, 1)


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines the network's shape.

    ``row_strides`` / ``az_strides`` have one entry for the stem and one per pyramid level
    (5 in all): each downsampling is a blur-pool (anti-aliased, circular along azimuth), so the
    network's total azimuth stride is ``prod(az_strides)``; it must divide ``width``.
    ``fusion_scales`` counts the fused levels from the deepest one: 4 = every level, 2 = the
    last two, 1 = none (the paper's ablation). ``bev`` only records which BEV the network was
    trained on (``ndt`` or the ``standard`` ablation); both have 4 channels. ``whitening``: the
    descriptor ends with a learned whitening (``mptf whiten``, ``training.whitening``).
    """

    rows: int = 32
    width: int = 1056
    riv_channels: int = 2
    bev_channels: int = 4
    stem_channels: int = 32
    channels: tuple[int, ...] = (64, 128, 256, 512)
    blocks: tuple[int, ...] = (2, 2, 2, 1)
    row_strides: tuple[int, ...] = (2, 2, 2, 2, 1)
    az_strides: tuple[int, ...] = (2, 2, 2, 2, 2)
    heads: int = 8
    ffn_ratio: int = 2
    clusters: int = 64
    descriptor_dim: int = 256
    gating: bool = True
    bev: str = "ndt"
    fusion_scales: int = 4
    attention: str = "cross"
    whitening: bool = False

    def __post_init__(self) -> None:
        # Lists from JSON/YAML become tuples, so the config stays hashable and comparable.
        for name in ("channels", "blocks", "row_strides", "az_strides"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if len(self.channels) != 4 or len(self.blocks) != 4:
            raise ValueError(f"channels and blocks need 4 levels, got {self.channels} and {self.blocks}")
        if len(self.row_strides) != 5 or len(self.az_strides) != 5:
            raise ValueError("row_strides and az_strides need 5 entries (stem + 4 levels)")
        if min(self.row_strides + self.az_strides) < 1 or min(self.blocks) < 1:
            raise ValueError("strides and block counts must be >= 1")
        if self.rows <= 0 or self.width <= 0:
            raise ValueError(f"rows and width must be positive, got {self.rows}x{self.width}")
        if self.width % self.azimuth_stride:
            raise ValueError(f"total azimuth stride {self.azimuth_stride} must divide width {self.width}")
        for c in self.channels:
            if c % self.heads:
                raise ValueError(f"channels {self.channels} must all be divisible by heads={self.heads}")
        if self.bev not in BEV_KINDS:
            raise ValueError(f"bev must be one of {BEV_KINDS}, got {self.bev!r}")
        if self.attention not in ATTENTION_KINDS:
            raise ValueError(f"attention must be one of {ATTENTION_KINDS}, got {self.attention!r}")
        if self.fusion_scales not in FUSION_SCALES:
            raise ValueError(f"fusion_scales must be one of {FUSION_SCALES}, got {self.fusion_scales!r}")
        if self.descriptor_dim <= 0 or self.clusters <= 0:
            raise ValueError("descriptor_dim and clusters must be positive")

    @property
    def azimuth_stride(self) -> int:
        """Total downsampling along azimuth (columns of input per column of the last level)."""
        return math.prod(self.az_strides)

    @property
    def row_stride(self) -> int:
        return math.prod(self.row_strides)

    def fused_levels(self) -> tuple[bool, ...]:
        """Which of the 4 levels carry a fusion block."""
        n = 0 if self.fusion_scales == 1 else self.fusion_scales
        return tuple(i >= 4 - n for i in range(4))

    @classmethod
    def paper(cls, rows: int = 32, **overrides: Any) -> ModelConfig:
        """The paper-size network (35.4M parameters; paper 35.83M): ResNet widths 64..512 with
        (2, 2, 2, 1) BasicBlocks, fusion at all 4 levels, NetVLAD with 64 clusters on the
        1024-d concatenated features, 256-d descriptor, total azimuth stride 32. ``rows=64``
        for KITTI."""
        return replace(cls(rows=rows), **overrides)

    @classmethod
    def shipped(cls, rows: int = 32, **overrides: Any) -> ModelConfig:
        """Mid-size network trained on CPU for the shipped model (about 8M parameters, 16 MB
        in fp16): half the paper's widths, one block per level, 32 NetVLAD clusters, and the
        stem subsampling azimuth by 4 (total azimuth stride 32) to keep training cheap."""
        base = cls(
            rows=rows,
            stem_channels=8,
            channels=(32, 64, 128, 256),
            blocks=(1, 1, 1, 1),
            row_strides=(2, 2, 2, 2, 1),
            az_strides=(4, 2, 2, 2, 1),
            heads=4,
            ffn_ratio=2,
            clusters=32,
        )
        return replace(base, **overrides)

    @classmethod
    def small(cls, rows: int = 32, **overrides: Any) -> ModelConfig:
        """Tiny network for CPU tests (a few hundred thousand parameters)."""
        base = cls(
            rows=rows,
            stem_channels=8,
            channels=(8, 16, 32, 32),
            blocks=(1, 1, 1, 1),
            row_strides=(2, 2, 2, 2, 1),
            az_strides=(2, 2, 2, 2, 1),
            heads=2,
            ffn_ratio=1,
            clusters=8,
        )
        return replace(base, **overrides)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for name in ("channels", "blocks", "row_strides", "az_strides"):
            out[name] = list(out[name])
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown ModelConfig fields: {sorted(unknown)}")
        return cls(**data)
