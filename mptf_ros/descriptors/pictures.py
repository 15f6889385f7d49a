"""Pictures of the network inputs (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mptf_ros.descriptors.projection import input_views
from mptf_ros.sensors.sensor_config import SensorConfig

CHANNELS = [
    ("RIV range / max_range", 0),
    ("RIV intensity", 1),
    ("NDT-BEV PDS_p (geometric density)", 0),
    ("NDT-BEV EN_p (geometric entropy)", 1),
    ("NDT-BEV PDS_it (intensity density)", 2),
    ("NDT-BEV EN_it (intensity entropy)", 3),
]


def render_input_views(xyz: np.ndarray, intensity: np.ndarray, cfg: SensorConfig, out: str | Path, title: str = "") -> Path:
    """Write the six input channels (2 RIV, 4 NDT-BEV) of one cloud to a PNG, stacked, with the
    azimuth on the x axis so the alignment of both views is visible."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    riv, bev = input_views(xyz, intensity, cfg)
    fig, axes = plt.subplots(6, 1, figsize=(14, 10.5), constrained_layout=True)
    for k, (ax, (name, ch)) in enumerate(zip(axes, CHANNELS)):
        img = riv[ch] if k < 2 else bev[ch]
        im = ax.imshow(img, aspect="auto", cmap="viridis" if k < 2 else "magma", vmin=0.0, vmax=1.0, interpolation="nearest")
        ylabel = "beam row" if k < 2 else f"range ring ({cfg.max_range / cfg.height:.1f} m)"
        ax.set_ylabel(ylabel, fontsize=8)
        ax.set_title(name, fontsize=9, loc="left")
        ax.set_xticks(np.linspace(0, cfg.width, 5))
        ax.set_xticklabels(["behind (-x)", "left (+y)", "ahead (+x)", "right (-y)", "behind"], fontsize=7)
        fig.colorbar(im, ax=ax, pad=0.01, fraction=0.02)
    if title:
        fig.suptitle(title, fontsize=11)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
