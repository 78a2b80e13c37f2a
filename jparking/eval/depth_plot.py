"""Picture of the depth loss's effect: true vs predicted depth of each camera feature cell.

A row per sample, the four cameras (front, left, right, rear) side by side, each as its
(h, w) feature map: the true depth along each cell's ray (train.depth_weight's target; grey where
the cell is not scored: the sky, or beyond the last depth bin) above the most likely bin of the
lift's depth distribution, both in metres on one colour scale.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from jparking.geometry import CAMERAS


def plot_depth(true_depths: Sequence[np.ndarray], pred_depths: Sequence[np.ndarray], d_max: float,
               path: str | Path, titles: Sequence[str] | None = None) -> Path:
    """Write a PNG of (4, h, w) true and predicted depths (metres, colours from 0 to `d_max`; a
    true depth of 0, a cell the depth loss does not score, is drawn grey), two rows per sample.
    Returns `path`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(true_depths) != len(pred_depths) or not len(true_depths):
        raise ValueError(f"plot_depth: {len(true_depths)} true and {len(pred_depths)} predicted maps; "
                         "expected the same non-zero number")
    cmap = plt.get_cmap("viridis").copy()
    cmap.set_bad("#b0b0b0")
    n = len(true_depths)
    fig, axes = plt.subplots(2 * n, 4, figsize=(8.0, 1.2 * 2 * n + 0.6), dpi=100, squeeze=False)
    for r, (t, p) in enumerate(zip(true_depths, pred_depths)):
        t = np.asarray(t, np.float64)
        shown = np.where(t > 0, t, np.nan)
        for k, (maps, what) in enumerate(((shown, "true"), (np.asarray(p, np.float64), "predicted"))):
            for c in range(4):
                ax = axes[2 * r + k, c]
                im = ax.imshow(maps[c], cmap=cmap, vmin=0.0, vmax=d_max, interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                name = CAMERAS[c].removeprefix("CAM_").lower()
                head = f"{titles[r]}: " if titles and c == 0 else ""
                ax.set_title(f"{head}{name}, {what}", fontsize=6)
    fig.colorbar(im, ax=axes, orientation="horizontal", fraction=0.03, pad=0.02, label="depth (m)")
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
