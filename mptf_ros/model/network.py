"""MPTF-Net: two ResNet pyramids (range image and BEV) fused by azimuth-aligned attention at
every level, aggregated by a context-gated NetVLAD into one unit-norm place descriptor."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mptf_ros.model.backbone import Stage, Stem
from mptf_ros.model.config import ModelConfig
from mptf_ros.model.fusion import CrossViewFusion, NoFusion
from mptf_ros.model.netvlad import NetVLAD

__all__ = ["MPTFNet", "Backbone"]


class Backbone(nn.Module):
    """One view's ResNet: a stem and 4 stages (pyramid levels). ``MPTFNet`` runs the two
    backbones level by level so the fusion can sit between the stages."""

    def __init__(self, in_ch: int, cfg: ModelConfig) -> None:
        super().__init__()
        self.stem = Stem(in_ch, cfg.stem_channels, cfg.row_strides[0], cfg.az_strides[0])
        widths = (cfg.stem_channels, *cfg.channels)
        self.stages = nn.ModuleList(
            Stage(widths[i], widths[i + 1], cfg.blocks[i], cfg.row_strides[i + 1], cfg.az_strides[i + 1])
            for i in range(4)
        )


class MPTFNet(nn.Module):
    """``forward(riv (B,2,H,W), bev (B,4,H,W)) -> (B, descriptor_dim)``, L2-normalised.

    ``azimuth_stride``: the total downsampling along azimuth; a cyclic shift of both inputs by
    a multiple of it leaves the descriptor unchanged (up to float rounding).

    With ``cfg.whitening`` the unit descriptor ``d`` becomes ``normalize(P (d - m))``: a fixed
    linear map learned after training (buffers ``whiten_mean`` m and ``whiten_proj`` P, identity
    until :func:`mptf_ros.training.whitening.whiten_network` sets them).
    """

    __jit_unused_properties__ = ["config"]

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.azimuth_stride = cfg.azimuth_stride
        self.rows = cfg.rows
        self.width = cfg.width
        self.riv_channels = cfg.riv_channels
        self.bev_channels = cfg.bev_channels
        self.riv_backbone = Backbone(cfg.riv_channels, cfg)
        self.bev_backbone = Backbone(cfg.bev_channels, cfg)
        cross = cfg.attention == "cross"
        self.fusions = nn.ModuleList(
            CrossViewFusion(c, cfg.heads, cfg.ffn_ratio, cross) if fused else NoFusion()
            for c, fused in zip(cfg.channels, cfg.fused_levels())
        )
        self.aggregator = NetVLAD(2 * cfg.channels[-1], cfg.clusters, cfg.descriptor_dim, cfg.gating)
        self.whitening = cfg.whitening
        # Saved only when used, so checkpoints of networks without whitening stay as they were.
        d = cfg.descriptor_dim if cfg.whitening else 0
        self.register_buffer("whiten_mean", torch.zeros(d), persistent=cfg.whitening)
        self.register_buffer("whiten_proj", torch.eye(d), persistent=cfg.whitening)

    @property
    def config(self) -> ModelConfig:
        return self.cfg

    def forward(self, riv: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        if riv.dim() != 4 or riv.shape[1] != self.riv_channels:
            raise ValueError("riv must be (B, " + str(self.riv_channels) + ", H, W), got " + str(list(riv.shape)))
        if bev.dim() != 4 or bev.shape[1] != self.bev_channels:
            raise ValueError("bev must be (B, " + str(self.bev_channels) + ", H, W), got " + str(list(bev.shape)))
        if riv.shape[2] != self.rows or riv.shape[3] != self.width or bev.shape[2] != self.rows or bev.shape[3] != self.width:
            raise ValueError(
                "inputs must be " + str(self.rows) + "x" + str(self.width) + ", got riv "
                + str(list(riv.shape)) + " and bev " + str(list(bev.shape))
            )
        if riv.shape[0] != bev.shape[0]:
            raise ValueError("riv and bev batch sizes differ")
        r = self.riv_backbone.stem(riv)
        b = self.bev_backbone.stem(bev)
        for riv_stage, bev_stage, fusion in zip(self.riv_backbone.stages, self.bev_backbone.stages, self.fusions):
            r, b = fusion(riv_stage(r), bev_stage(b))
        d = F.normalize(self.aggregator(torch.cat([r, b], dim=1)), dim=1)
        if self.whitening:
            d = F.normalize((d - self.whiten_mean) @ self.whiten_proj.t(), dim=1)
        return d
