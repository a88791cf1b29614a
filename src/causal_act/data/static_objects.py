"""The small objects that never move in a camera's view of the demonstrations (issue 27's static-object erasing).

    objects = find_static_objects(demos, train_episodes)   # what `ACTConfig.static_erasing` erases

A fixed camera sees the table, the robot's base and whatever lies still in every demonstration in the same pixels.
The per-pixel median of the demonstrations' frames is that static *background* (the arms move and the target cube
is placed anew each episode, so neither survives the median; the arms' most frequent pose may). Its small details
are the pixels that differ from a median filter of the background over a window larger than them (`window`) by
more than `contrast` levels in some colour channel; each connected group of them is one static object, and the
filtered background is what lies around it (its *fill*). The training images of a policy with
`static_erasing = p` have each object replaced by its fill with probability p (`data.erasing.
erase_static_objects`), where the image still shows the background there (an arm over it is left alone), so the
policy learns to act with or without the things that were always there. It uses the camera images of the
demonstrations only (what a real robot has), not the simulator's object list.

The converse, `varying_cells`: the cells of a grid over the camera image in which the episodes' first frames
differ from their per-pixel median (where each episode's reset puts something anew, the target cube here). A
search's rule can keep them whatever their average effect on the return (issue 27, round 17): a cell that holds
the cube in a few episodes matters on those only, so its average effect is small.

numpy and scipy only: no torch, no simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

FRAME_EVERY = 10  # every 10th frame of each episode: 40 of 400, plenty for a median
WINDOW = 15  # pixels: the median filter's window, larger than the objects it finds
CONTRAST = 40  # levels (of 255) in some channel between an object's pixel and the filtered background
MIN_PIXELS = 4  # varying_cells: pixels of a cell that must differ in one frame (a 2 x 2 patch, not a stray pixel)
COMPACT_SIDE = 3  # a compact object (a thing on the table, not an edge of the robot): at least 3 pixels each way ...
COMPACT_FILL = 0.8  # ... filling at least 80% of its bounding box
PLACED_LEVELS = 4  # placed_colours: the colours of what resets place, quantized to 4 levels a channel ...
PLACED_SHARE = 0.1  # ... each kept if it holds 10% of those pixels


@dataclass(frozen=True)
class StaticObjects:
    """background (H, W, 3) uint8: the demonstrations' per-pixel median frame; fill (H, W, 3) uint8: the background
    median-filtered (what lies around each object); labels (H, W) int32: 0 or the object's number 1..count."""

    background: np.ndarray
    fill: np.ndarray
    labels: np.ndarray
    count: int
    # (K, 3) uint8: the colours of what each episode's reset places anew (`placed_colours`: the target cube here),
    # which static-object pasting can keep its copies away from; empty when not found.
    placed: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))

    def sizes(self) -> list[int]:
        """Pixels of each object, in label order."""
        return np.bincount(self.labels.ravel(), minlength=self.count + 1)[1:].tolist()

    def compact(self, min_side: int = COMPACT_SIDE, min_fill: float = COMPACT_FILL) -> list[int]:
        """The labels of the compact objects: a bounding box at least ``min_side`` pixels each way, at least
        ``min_fill`` of it the object's (the things lying on the table; the thin edges and arcs of the robot's
        resting arms, which the median frame also holds, are not). What static-object pasting copies."""
        out = []
        for k, box in enumerate(ndimage.find_objects(self.labels, self.count), start=1):
            if box is None:
                continue
            height, width = box[0].stop - box[0].start, box[1].stop - box[1].start
            if min(height, width) >= min_side and (self.labels[box] == k).sum() >= min_fill * height * width:
                out.append(k)
        return out


def find_static_objects(demos, episodes: list[int], every: int = FRAME_EVERY, window: int = WINDOW,
                        contrast: float = CONTRAST) -> StaticObjects:
    """The static objects in the frames of `episodes` of `demos` (a `Demonstrations`; every `every`-th frame)."""
    if not episodes:
        raise ValueError("find_static_objects needs at least one episode")
    frames = np.stack([demos.frame(e, t) for e in episodes for t in range(0, len(demos.qpos[e]), every)])
    objects = static_objects_of(frames, window=window, contrast=contrast)
    first = np.stack([demos.frame(e, 0) for e in episodes])  # (E, H, W, 3): each reset's scene
    return replace(objects, placed=placed_colours(first, contrast=contrast)) if len(episodes) > 1 else objects


def static_objects_of(frames: np.ndarray, window: int = WINDOW, contrast: float = CONTRAST) -> StaticObjects:
    """The static objects of a stack of frames (N, H, W, 3) uint8 (see the module docstring)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (N, H, W, 3) uint8; got {frames.shape} {frames.dtype}")
    background = np.median(frames, axis=0)  # (H, W, 3)
    fill = np.stack([ndimage.median_filter(background[..., c], size=window, mode="nearest") for c in range(3)], -1)
    detail = np.abs(background - fill).max(axis=-1) > contrast  # (H, W)
    labels, count = ndimage.label(detail)
    return StaticObjects(background.round().astype(np.uint8), fill.round().astype(np.uint8),
                         labels.astype(np.int32), int(count))


def varying_cells(frames: np.ndarray, grid: tuple[int, int], contrast: float = CONTRAST,
                  min_pixels: int = MIN_PIXELS) -> np.ndarray:
    """(R, C) bool: the cells of an R x C grid over frames (N, H, W, 3) uint8 in which at least `min_pixels`
    pixels of some frame differ from the frames' per-pixel median by more than `contrast` levels in some channel.
    Meant for the first frames of many episodes: what the episodes' resets place differently."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (N, H, W, 3) uint8; got {frames.shape} {frames.dtype}")
    rows, cols = grid
    n, h, w, _ = frames.shape
    if h % rows or w % cols:
        raise ValueError(f"a {rows} x {cols} grid does not divide {h} x {w} frames into equal cells")
    median = np.median(frames, axis=0)  # (H, W, 3)
    differs = (np.abs(frames.astype(np.float32) - median) > contrast).any(axis=-1)  # (N, H, W)
    per_cell = differs.reshape(n, rows, h // rows, cols, w // cols).sum(axis=(2, 4))  # (N, R, C)
    return (per_cell >= min_pixels).any(axis=0)


def placed_colours(first_frames: np.ndarray, contrast: float = CONTRAST, levels: int = PLACED_LEVELS,
                   share: float = PLACED_SHARE) -> np.ndarray:
    """(K, 3) uint8: the colours of what the episodes' resets place anew, from their first frames (N, H, W, 3)
    uint8: the pixels that differ from the frames' per-pixel median by more than `contrast` levels in some
    channel (the target cube here; the arms start where they always do), their colours quantized to `levels` a
    channel, and the mean colour of each quantized colour that holds at least `share` of those pixels."""
    frames = np.asarray(first_frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (N, H, W, 3) uint8; got {frames.shape} {frames.dtype}")
    median = np.median(frames, axis=0)  # (H, W, 3)
    pixels = frames[(np.abs(frames.astype(np.float32) - median) > contrast).any(axis=-1)]  # (P, 3)
    if len(pixels) == 0:
        return np.zeros((0, 3), np.uint8)
    bins = (pixels.astype(np.int64) * levels // 256) @ np.array([levels * levels, levels, 1])  # (P,)
    kept = [b for b, n in zip(*np.unique(bins, return_counts=True)) if n >= share * len(pixels)]
    return np.stack([pixels[bins == b].mean(axis=0).round() for b in kept]).astype(np.uint8) if kept else \
        np.zeros((0, 3), np.uint8)


def demonstration_cells(demos, episodes: list[int], grid: tuple[int, int], every: int = FRAME_EVERY) -> np.ndarray:
    """(R, C) bool: the cells where the frames of `episodes` of `demos` change, every `every`-th frame of each
    (`varying_cells` over the whole episodes: where the arms and the cube pass). A graph read from the
    demonstrations alone, no rollout (issue 44's demonstration graph)."""
    if not episodes:
        raise ValueError("demonstration_cells needs at least one episode")
    frames = np.stack([demos.frame(e, t) for e in episodes for t in range(0, len(demos.qpos[e]), every)])
    return varying_cells(frames, grid)
