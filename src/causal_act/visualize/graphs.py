"""Pictures of a graph search: the learned graph over a camera frame, and the return per iteration."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402


def cells_to_image(cells: np.ndarray, image_hw: Sequence[int], stride: int) -> np.ndarray:
    """(H, W) nearest-neighbour upsampling of an (H', W') map of feature cells to the image.

    Pixel row y belongs to cell y // stride (the backbone's output stride), clipped to the last cell: the
    cells of a strided ResNet cover stride x stride blocks from the top-left corner, the last row / column
    also taking any remainder."""
    h, w = (int(v) for v in image_hw)
    ch, cw = cells.shape
    rows = np.minimum(np.arange(h) // stride, ch - 1)
    cols = np.minimum(np.arange(w) // stride, cw - 1)
    return np.asarray(cells)[rows[:, None], cols[None, :]]  # (H, W)


def graph_heatmap(out: str | Path, frame: np.ndarray, cell_maps: Sequence[np.ndarray], titles: Sequence[str],
                  stride: int, suptitle: str = "", labels: Sequence[str] | None = None, alpha: float = 0.55) -> Path:
    """One panel per (H', W') map in `cell_maps` (values in [0, 1], e.g. the fraction of a graph's entries kept
    per cell), each upsampled to the (H, W, 3) frame and overlaid on it; `labels` name the colour bars."""
    frame = np.asarray(frame)
    h, w = frame.shape[:2]
    n = len(cell_maps)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 5.2 * h / w + 0.9), dpi=110, squeeze=False)
    labels = labels or ["fraction kept per cell"] * n
    for ax, cells, title, label in zip(axes[0], cell_maps, titles, labels):
        cells = np.asarray(cells, dtype=np.float64)
        ax.imshow(frame)
        im = ax.imshow(cells_to_image(cells, (h, w), stride), cmap="viridis", vmin=0.0, vmax=1.0, alpha=alpha,
                       interpolation="nearest")
        # Cell boundaries, so that a coarse grid reads as cells rather than as a blur.
        for y in range(1, cells.shape[0]):
            ax.axhline(min(y * stride, h) - 0.5, color="white", lw=0.4, alpha=0.6)
        for x in range(1, cells.shape[1]):
            ax.axvline(min(x * stride, w) - 0.5, color="white", lw=0.4, alpha=0.6)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
        fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02, label=label)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return _save(fig, out)


def search_curve(out: str | Path, returns: Sequence[float], title: str = "") -> Path:
    """Return of every iteration (dots) with its running mean (line)."""
    r = np.asarray(returns, dtype=np.float64)
    it = np.arange(len(r))
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
    if len(r):
        ax.plot(it, r, "o", ms=3.5, alpha=0.7, label="return of the iteration")
        ax.plot(it, np.cumsum(r) / (it + 1), "-", lw=1.8, label="running mean")
        ax.legend(fontsize=8, loc="best")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("iteration (sampled graph)")
    ax.set_ylabel("episode return (sum of staged rewards)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    return _save(fig, out)


def _save(fig, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
