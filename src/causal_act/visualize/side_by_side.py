"""Rollouts side by side: several policies on the same seed in several scenes, as one MP4 and one contact sheet.

    rollouts = [Rollout("ACT", "distractors", "transferred", Path(".../seed_300000.mp4")), ...]
    grid_video(rollouts, "outputs/quickstart/side_by_side.mp4")      # rows = policies, columns = scenes
    contact_sheet(rollouts, "outputs/quickstart/contact_sheet.png")  # one row per rollout, a few frames each

The frames come from the MP4s an evaluation writes (`evaluate(..., videos=1)`: the policy's own camera images
at its image size); every tile is labelled with its policy, scene and outcome. Numpy and Pillow only (Pillow comes
with matplotlib), so the pictures have exact pixel sizes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from PIL import Image, ImageDraw, ImageFont

OUTCOMES = {0: "missed the cube", 1: "touched it", 2: "lifted it", 3: "handed it over", 4: "transferred it"}
BACKGROUND = (255, 255, 255)
INK = (20, 20, 20)
SUCCESS_INK = (0, 110, 40)
FAILURE_INK = (170, 20, 20)
MACRO_BLOCK = 8  # the video encoder's block size: frames are padded to a multiple of it


@dataclass(frozen=True)
class Rollout:
    """One recorded episode: the policy, the scene, how far it got (the staged reward's maximum) and its MP4."""

    policy: str
    scene: str
    max_reward: int
    video: Path

    @property
    def outcome(self) -> str:
        return OUTCOMES.get(self.max_reward, f"reward {self.max_reward}")

    @property
    def transferred(self) -> bool:
        return self.max_reward == max(OUTCOMES)


def read_frames(video: str | Path) -> tuple[np.ndarray, float]:
    """All frames of an MP4 as a (T, H, W, 3) uint8 array, and its frame rate."""
    with imageio.get_reader(video) as reader:
        fps = float(reader.get_meta_data()["fps"])
        return np.stack([np.asarray(frame) for frame in reader]), fps


def _font(size: int) -> ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def label_bar(lines: list[tuple[str, tuple[int, int, int]]], width: int, font_size: int) -> np.ndarray:
    """A white bar of `width` pixels with one text line per (text, colour), as an (H, W, 3) uint8 array."""
    line_height = round(font_size * 1.25)
    bar = Image.new("RGB", (width, line_height * len(lines) + font_size // 3), BACKGROUND)
    draw = ImageDraw.Draw(bar)
    for i, (text, colour) in enumerate(lines):
        draw.text((font_size // 3, font_size // 6 + i * line_height), text, fill=colour, font=_font(font_size))
    return np.asarray(bar)


def _tile_label(rollout: Rollout) -> list[tuple[str, tuple[int, int, int]]]:
    colour = SUCCESS_INK if rollout.transferred else FAILURE_INK
    return [(f"{rollout.policy} in {rollout.scene}", INK), (rollout.outcome, colour)]


def _upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour enlargement of (..., H, W, 3) frames by an integer factor."""
    return frames if scale == 1 else frames.repeat(scale, axis=-3).repeat(scale, axis=-2)


def _pad(image: np.ndarray, border: int) -> np.ndarray:
    return np.pad(image, ((border, border), (border, border), (0, 0)), constant_values=255)


def _grid(rows: list[list[np.ndarray]], border: int) -> np.ndarray:
    """Images of equal size in rows, each with a white border."""
    return np.concatenate([np.concatenate([_pad(img, border) for img in row], axis=1) for row in rows], axis=0)


def _layout(rollouts: list[Rollout]) -> tuple[list[str], list[str]]:
    """(policies, scenes) in their order of appearance; every (policy, scene) pair must be there once."""
    policies = list(dict.fromkeys(r.policy for r in rollouts))
    scenes = list(dict.fromkeys(r.scene for r in rollouts))
    pairs = [(r.policy, r.scene) for r in rollouts]
    if sorted(pairs) != sorted((p, s) for p in policies for s in scenes):
        raise ValueError(f"side by side needs each policy in each scene exactly once; got {pairs}")
    return policies, scenes


def grid_video(rollouts: list[Rollout], out: str | Path, scale: int = 2, font_size: int = 15,
               title: str | None = None) -> Path:
    """One MP4 of the rollouts played together: rows = policies, columns = scenes, each tile labelled (policy,
    scene, outcome), enlarged `scale` times, under an optional title (lines split at newlines). Shorter videos
    hold their last frame."""
    policies, scenes = _layout(rollouts)
    by_pair = {(r.policy, r.scene): r for r in rollouts}
    videos = {pair: read_frames(r.video) for pair, r in by_pair.items()}
    frames = {pair: _upscale(video, scale) for pair, (video, _) in videos.items()}
    fps = next(iter(videos.values()))[1]
    width = next(iter(frames.values())).shape[2]
    labels = {pair: label_bar(_tile_label(r), width, font_size) for pair, r in by_pair.items()}
    length = max(len(f) for f in frames.values())
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    heading = None  # the title's bar, made once for the width of the grid
    with imageio.get_writer(out, fps=fps, macro_block_size=MACRO_BLOCK) as writer:
        for t in range(length):
            rows = [[np.concatenate([labels[p, s], frames[p, s][min(t, len(frames[p, s]) - 1)]], axis=0)
                     for s in scenes] for p in policies]
            frame = _grid(rows, border=4)
            heading = _title_bar(title, frame.shape[1], font_size) if heading is None else heading
            writer.append_data(_whole_blocks(np.concatenate([heading, frame], axis=0)))
    return out


def contact_sheet(rollouts: list[Rollout], out: str | Path, frames: int = 6, scale: int = 1, font_size: int = 13,
                  title: str | None = None, colors: int | None = None) -> Path:
    """A PNG with one row per rollout: its label, then `frames` frames evenly spaced from the first to the last
    (each headed by its time), under an optional title (lines split at newlines). `colors`: quantize to that
    many palette colours (a smaller file)."""
    if frames < 2:
        raise ValueError(f"a contact sheet needs at least 2 frames a rollout; got {frames}")
    label_width = max(_text_width(line, font_size) for r in rollouts for line, _ in _tile_label(r)) + font_size
    rows, times = [], None
    for rollout in rollouts:
        video, fps = read_frames(rollout.video)
        picks = np.linspace(0, len(video) - 1, frames).round().astype(int)
        times = picks / fps if times is None else times
        shots = _upscale(video[picks], scale)
        rows.append([_fit(label_bar(_tile_label(rollout), label_width, font_size), shots.shape[1], label_width),
                     *shots])
    width = rows[0][1].shape[1]
    header = [_blank(font_size * 2, label_width)] + [
        _fit(label_bar([(f"t = {t:.1f} s", INK)], width, font_size), font_size * 2, width) for t in times]
    sheet = _grid([header, *rows], border=3)
    sheet = np.concatenate([_title_bar(title, sheet.shape[1], font_size), sheet], axis=0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    image = Image.fromarray(sheet)
    if colors:
        image = image.quantize(colors=colors, dither=Image.Dither.NONE)
    image.save(out, optimize=True)
    return out


def _title_bar(title: str | None, width: int, font_size: int) -> np.ndarray:
    """A bar with `title`, one line per line of it; empty (height 0) without a title."""
    if not title:
        return np.zeros((0, width, 3), np.uint8)
    return label_bar([(line, INK) for line in title.split("\n")], width, font_size)


def _text_width(text: str, font_size: int) -> int:
    return int(np.ceil(_font(font_size).getlength(text)))


def _blank(height: int, width: int) -> np.ndarray:
    return np.full((height, width, 3), 255, np.uint8)


def _fit(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """`image` on a white canvas of (height, width), its top-left corner kept (cropped if larger)."""
    canvas = _blank(height, width)
    h, w = min(height, image.shape[0]), min(width, image.shape[1])
    canvas[:h, :w] = image[:h, :w]
    return canvas


def _whole_blocks(image: np.ndarray) -> np.ndarray:
    """`image` padded with white to whole macro blocks (else the video writer resizes every frame)."""
    h, w = image.shape[:2]
    return np.pad(image, ((0, -h % MACRO_BLOCK), (0, -w % MACRO_BLOCK), (0, 0)), constant_values=255)
