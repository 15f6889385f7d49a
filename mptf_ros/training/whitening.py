"""Learned whitening of the global descriptor, fitted after training.

Radenović, Tolias and Chum ("Fine-tuning CNN image retrieval with no human annotation",
TPAMI 2018): whiten with the covariance of the differences between descriptors of the same
place (so the directions in which revisits vary count less), then rotate onto the principal
axes of all whitened descriptors. Descriptors are centred, mapped and L2-normalised again; the
map is a fixed linear layer, so the descriptor stays invariant to yaw. NetVLAD descriptors
gain much from it (Arandjelović et al., NetVLAD, CVPR 2016, use PCA whitening).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from mptf_ros.training.mining import FramePool

__all__ = ["learn_whitening", "whitening_pairs", "whiten_network"]


def learn_whitening(descriptors: np.ndarray, pairs: np.ndarray, shrinkage: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """``(mean (D,), proj (D, D))`` such that ``normalize(proj @ (d - mean))`` is the whitened
    descriptor. ``pairs`` (P, 2): rows of ``descriptors`` showing the same place.
    ``shrinkage`` adds that fraction of the mean eigenvalue to the pair covariance, so the
    directions where few pairs differ are not blown up."""
    x = np.asarray(descriptors, dtype=np.float64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"need (N >= 2, D) descriptors, got shape {x.shape}")
    if len(pairs) == 0:
        raise ValueError("no positive pairs to learn the whitening from")
    if pairs.min() < 0 or pairs.max() >= len(x):
        raise ValueError(f"pair rows must lie in [0, {len(x)})")
    if not shrinkage >= 0:
        raise ValueError(f"shrinkage must be >= 0, got {shrinkage}")
    dim = x.shape[1]
    mean = x.mean(axis=0)
    diff = x[pairs[:, 0]] - x[pairs[:, 1]]
    within = diff.T @ diff / len(diff)
    within += (shrinkage * np.trace(within) / dim + 1e-12) * np.eye(dim)
    w, v = np.linalg.eigh(within)
    inv_sqrt = (v / np.sqrt(w)) @ v.T
    z = (x - mean) @ inv_sqrt.T
    _, rot = np.linalg.eigh(z.T @ z / len(z))
    proj = rot[:, ::-1].T @ inv_sqrt  # principal axes first
    return mean.astype(np.float32), proj.astype(np.float32)


def whitening_pairs(pool: FramePool, radius: float, max_pairs: int = 200_000, seed: int = 0) -> np.ndarray:
    """Same-place pairs ``(i, j)``, i < j, of a :class:`FramePool`: its positives (another
    drive, or its own after ``min_gap_s``) no farther than ``radius`` metres; a random subset
    when there are more than ``max_pairs``."""
    out = []
    for i in range(len(pool)):
        pos = pool.positives(i)
        pos = pos[pos > i]
        if len(pos):
            d = np.linalg.norm(pool.positions[pos, :2] - pool.positions[i, :2], axis=1)
            pos = pos[d <= radius]
            out.append(np.stack([np.full(len(pos), i), pos], axis=1))
    pairs = np.concatenate(out) if out else np.zeros((0, 2), np.int64)
    if len(pairs) > max_pairs:
        pairs = pairs[np.sort(np.random.default_rng(seed).choice(len(pairs), max_pairs, replace=False))]
    return pairs


def whiten_network(net: Any, mean: np.ndarray, proj: np.ndarray) -> Any:
    """A copy of the :class:`~mptf_ros.model.MPTFNet` ``net`` that ends with the whitening."""
    import torch

    from mptf_ros.model import MPTFNet

    dim = net.config.descriptor_dim
    if np.shape(mean) != (dim,) or np.shape(proj) != (dim, dim):
        raise ValueError(f"whitening must be ({dim},) and ({dim}, {dim}), got {np.shape(mean)} and {np.shape(proj)}")
    out = MPTFNet(replace(net.config, whitening=True))
    state = {k: v for k, v in net.state_dict().items() if not k.startswith("whiten_")}
    state["whiten_mean"] = torch.as_tensor(mean, dtype=torch.float32)
    state["whiten_proj"] = torch.as_tensor(proj, dtype=torch.float32)
    out.load_state_dict(state)
    return out.to(next(net.parameters()).device).train(net.training)
