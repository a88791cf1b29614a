"""Pictures of a graph search: the learned graph over a camera frame, and the return per iteration."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from causal_act.visualize.figure import save_figure  # noqa: E402


def pixel_cells(n_pixels: int, n_cells: int, stride: int | None) -> np.ndarray:
    """(n_pixels,) the cell of each pixel row (or column).

    stride given (a feature-site graph): pixel y belongs to cell y // stride (the backbone's output stride),
    clipped to the last cell: the cells of a strided ResNet cover stride x stride blocks from the top-left
    corner, the last row / column also taking any remainder. stride None (an image-site graph): the image
    is split evenly, pixel y in cell floor(y * n_cells / n_pixels), as the policy blanks its patches
    (nearest-neighbour upsampling of the cell mask)."""
    y = np.arange(n_pixels)
    if stride is None:
        return y * n_cells // n_pixels
    return np.minimum(y // stride, n_cells - 1)


def cells_to_image(cells: np.ndarray, image_hw: Sequence[int], stride: int | None) -> np.ndarray:
    """(H, W) nearest-neighbour upsampling of an (H', W') map of cells to the image (see `pixel_cells`)."""
    h, w = (int(v) for v in image_hw)
    ch, cw = cells.shape
    rows, cols = pixel_cells(h, ch, stride), pixel_cells(w, cw, stride)
    return np.asarray(cells)[rows[:, None], cols[None, :]]  # (H, W)


def _cell_edges(n_pixels: int, n_cells: int, stride: int | None) -> list[int]:
    """The first pixel of each cell after the first."""
    idx = pixel_cells(n_pixels, n_cells, stride)
    return [int(np.flatnonzero(idx == c)[0]) for c in range(1, n_cells) if (idx == c).any()]


def graph_heatmap(out: str | Path, frame: np.ndarray, cell_maps: Sequence[np.ndarray], titles: Sequence[str],
                  stride: int | None, suptitle: str = "", labels: Sequence[str] | None = None,
                  alpha: float = 0.55) -> Path:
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
        for y in _cell_edges(h, cells.shape[0], stride):
            ax.axhline(y - 0.5, color="white", lw=0.4, alpha=0.6)
        for x in _cell_edges(w, cells.shape[1], stride):
            ax.axvline(x - 0.5, color="white", lw=0.4, alpha=0.6)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
        fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02, label=label)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return save_figure(fig, out)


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
    return save_figure(fig, out)


def graph_view(out: str | Path, frames: Sequence[np.ndarray], cells: np.ndarray, titles: Sequence[str],
               suptitle: str = "", blank: Sequence[float] = (0.485, 0.456, 0.406)) -> Path:
    """What an image-site policy sees under a graph: each (H, W, 3) uint8 frame as is (top row) and with the
    patches of the dropped cells blanked to `blank` (the ImageNet mean colour the policy uses; bottom row)."""
    n = len(frames)
    h, w = np.asarray(frames[0]).shape[:2]
    keep = cells_to_image(np.asarray(cells, dtype=np.float64), (h, w), None)[..., None]  # (H, W, 1)
    fill = np.asarray(blank, dtype=np.float64) * 255.0
    fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 2 * 4.2 * h / w + 0.8), dpi=110, squeeze=False)
    for j, (frame, title) in enumerate(zip(frames, titles)):
        frame = np.asarray(frame, dtype=np.float64)
        seen = frame * keep + fill * (1.0 - keep)
        for i, (img, what) in enumerate(((frame, "camera"), (seen, "what the policy sees"))):
            axes[i, j].imshow(img.astype(np.uint8), interpolation="nearest")
            axes[i, j].set_title(f"{title}: {what}", fontsize=8)
            axes[i, j].axis("off")
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return save_figure(fig, out)


def search_fit(out: str | Path, predicted: Sequence[float], observed: Sequence[float], title: str = "",
               xlabel: str = "predicted return", ylabel: str = "observed return",
               means: tuple[Sequence[float], Sequence[float], int] | None = None) -> Path:
    """The search's fit: each episode's observed return against the linear model's prediction; with `means`
    ((predicted, observed, E) of each graph's mean over its E seeds), those too, over the episodes."""
    p, o = np.asarray(predicted, dtype=np.float64), np.asarray(observed, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(4.8, 4.4), dpi=110)
    ax.plot(p, o, "o", ms=3.0, alpha=0.5, label="episodes" if means is not None else None)
    if means is not None:
        ax.plot(np.asarray(means[0], np.float64), np.asarray(means[1], np.float64), "o", ms=3.0, alpha=0.8,
                color="tab:orange", label=f"graph means over {means[2]} seeds")
    if len(p):
        lo, hi = float(min(p.min(), o.min())), float(max(p.max(), o.max()))
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="observed = predicted")
        ax.legend(fontsize=8, loc="best")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    return save_figure(fig, out)
