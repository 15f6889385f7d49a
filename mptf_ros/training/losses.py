"""Triplet margin loss with the paper's mining.

For each anchor: the hardest positive in descriptor space (the farthest of its sampled
positives); among its negatives, those within the margin (``d_neg < d_pos + margin``) are kept
and each contributes ``margin + d_pos - d_neg``. Descriptors are L2-normalised, distances are
Euclidean.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["TripletStats", "triplet_margin_loss"]


@dataclass
class TripletStats:
    """What one loss evaluation saw (for the logs)."""

    loss: float
    active: int
    d_pos: float
    d_neg: float
    anchors: int


def triplet_margin_loss(desc, anchor, pos, neg_mask, margin: float = 0.5):
    """Loss over a batch of descriptors.

    ``desc`` (N, D) tensor; ``anchor`` (A,) and ``pos`` (A, P) long tensors indexing ``desc``;
    ``neg_mask`` (A, N) bool tensor of which rows are negatives of each anchor. Returns
    ``(loss tensor, TripletStats)``; the loss is the mean over the active (margin-violating)
    triplets, 0 when none is.
    """
    import torch

    if desc.ndim != 2:
        raise ValueError(f"desc must be (N, D), got {tuple(desc.shape)}")
    if pos.ndim != 2 or pos.shape[0] != anchor.shape[0] or neg_mask.shape != (anchor.shape[0], desc.shape[0]):
        raise ValueError(
            f"inconsistent shapes: anchor {tuple(anchor.shape)}, pos {tuple(pos.shape)}, "
            f"neg_mask {tuple(neg_mask.shape)}, desc {tuple(desc.shape)}"
        )
    desc = desc.float()
    a = desc[anchor]  # (A, D)
    # Euclidean distances from each anchor to every batch descriptor, (A, N).
    # Expanded form with a floor, so the anchor's zero distance to itself has a finite gradient.
    sq = (a * a).sum(1, keepdim=True) + (desc * desc).sum(1)[None, :] - 2.0 * a @ desc.T
    d_all = sq.clamp_min(1e-12).sqrt()
    d_pos_all = torch.gather(d_all, 1, pos)  # (A, P)
    d_pos = d_pos_all.max(dim=1).values  # hardest positive
    viol = margin + d_pos[:, None] - d_all  # (A, N)
    active = neg_mask & (viol > 0)
    n_active = int(active.sum())
    if n_active:
        loss = viol[active].mean()
    else:
        loss = (d_all * 0).sum()
    with torch.no_grad():
        dn = d_all[neg_mask]
        stats = TripletStats(
            loss=float(loss.detach()),
            active=n_active,
            d_pos=float(d_pos.mean()),
            d_neg=float(dn.mean()) if dn.numel() else float("nan"),
            anchors=int(anchor.shape[0]),
        )
    return loss, stats
