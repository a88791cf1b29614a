"""The erasing of training images, a transform of the training data path (issue 27): applied to a raw batch
before the policy's loss, in training only (the trainer's `LossModule`, the LeRobot plugin's `forward`).

    erasing = ImageErasing.for_policy(config, static_objects)   # None when the config erases nothing
    batch = erasing(batch, policy)                               # OBS_IMAGE as float in [0, 1], erased

Three kinds, in this order, then a change of light (each draws from torch's global RNG, seeded per step by the
trainer):
- Random Erasing with the local background (`ACTConfig.image_erasing` rectangles an image, `erase_rectangles`);
- static-object erasing (`ACTConfig.static_erasing`): each of the demonstrations' static objects
  (`data.static_objects`) replaced by its fill with that probability where the image still shows the background;
- static-object pasting (`ACTConfig.static_paste`, issue 45): each compact one (`StaticObjects.compact`) copied,
  with that probability, to a random place on the surface it lies on, at a random size and colour, where the
  image shows the background (never over the arms or the cube);
- brightness jitter (`ACTConfig.brightness_jitter` = a): each image multiplied by a factor drawn from
  [1 - a, 1 + a] (a dimmer or brighter light), last, since the others compare the image with the background.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from causal_act.policies.act.normalization import to_unit_range
from causal_act.policies.keys import GRAPH, OBS_IMAGE, OBS_QPOS


def erase_rectangles(x: Tensor, n: int, size: tuple[int, int], generator: torch.Generator | None = None) -> Tensor:
    """Random Erasing with the local background: ``n`` rectangles in each image of ``x`` (B, C, H, W), sides
    drawn uniformly from ``size`` = (smallest, largest) pixels, placed uniformly, each filled with the patch of
    its own size next to it (one of the four neighbours, at random; clipped at the image's border), so that a
    small object under a rectangle goes and one beside it may appear. Where rectangles overlap the last one's
    fill wins. Draws from ``generator`` (None: torch's global RNG)."""
    b, c, h, w = x.shape
    lo, hi = size
    kw = {"generator": generator, "device": x.device}
    sides = torch.randint(lo, hi + 1, (2, b, n), **kw)  # (2, B, n): heights, widths
    top = (torch.rand(b, n, **kw) * (h - sides[0] + 1)).long()  # (B, n)
    left = (torch.rand(b, n, **kw) * (w - sides[1] + 1)).long()  # (B, n)
    direction = torch.randint(0, 4, (b, n), **kw)  # (B, n): the neighbour above, below, left or right
    dy = torch.where(direction == 0, -sides[0], torch.where(direction == 1, sides[0], 0))  # (B, n)
    dx = torch.where(direction == 2, -sides[1], torch.where(direction == 3, sides[1], 0))  # (B, n)
    src = torch.arange(h * w, device=x.device).view(1, h, w).repeat(b, 1, 1)  # (B, H, W): each pixel's source
    rows, cols = torch.arange(h, device=x.device), torch.arange(w, device=x.device)
    for i, (hs, ws, t, lft, oy, ox) in enumerate(zip(*(v.tolist() for v in (sides[0], sides[1], top, left, dy, dx)))):
        for k in range(n):  # in order, so the last rectangle's fill wins where they overlap
            rr = (rows[t[k]:t[k] + hs[k]] + oy[k]).clamp(0, h - 1)  # (hs,) source rows
            cc = (cols[lft[k]:lft[k] + ws[k]] + ox[k]).clamp(0, w - 1)  # (ws,) source columns
            src[i, t[k]:t[k] + hs[k], lft[k]:lft[k] + ws[k]] = rr[:, None] * w + cc[None, :]
    return x.flatten(2).gather(2, src.flatten(1)[:, None].expand(b, c, h * w)).view(b, c, h, w)  # (B, C, H, W)


def erase_static_objects(x: Tensor, background: Tensor, fill: Tensor, labels: Tensor, count: int, p: float,
                         tolerance: float = 30 / 255, generator: torch.Generator | None = None) -> Tensor:
    """Static-object erasing: each of the ``count`` objects of ``labels`` (H, W; 0 = none, 1..count) is replaced in
    each image of ``x`` (B, 3, H, W, in [0, 1]) by ``fill`` (3, H, W) with probability ``p``, at the pixels where
    the image still shows ``background`` (3, H, W; within ``tolerance`` in every channel), so an arm over an object
    is left as it is (`data.static_objects`). Draws from ``generator`` (None: torch's global RNG)."""
    b = x.shape[0]
    erased = torch.rand(b, count + 1, generator=generator, device=x.device) < p  # (B, count + 1)
    erased[:, 0] = False  # label 0: no object
    where = erased[:, labels.long()]  # (B, H, W)
    shown = ((x - background[None]).abs() <= tolerance).all(dim=1)  # (B, H, W): the background is visible
    return torch.where((where & shown)[:, None], fill[None].to(x.dtype), x)  # (B, 3, H, W)


COLOUR_DRAWS = 8  # paste_static_objects: colour candidates a copy, when some colours are to be avoided


@dataclass(frozen=True)
class PasteTemplate:
    """One compact static object as pasting copies it (`paste_templates`): the same for every batch."""

    mask: Tensor  # (h_k, w_k) float, 1 on the object's pixels of its bounding box
    shading: Tensor  # (h_k, w_k): the background's luminance over the object's mean (1 on average over it)
    surface: Tensor  # (H, W) bool: the surface it lies on (the background has the colour around the object)


def paste_templates(background: Tensor, fill: Tensor, labels: Tensor, objects: list[int],
                    tolerance: float = 30 / 255) -> list[PasteTemplate]:
    """What `paste_static_objects` copies of each object of ``objects`` (labels of ``labels``, (H, W)), cut from
    ``background`` (3, H, W) and ``fill`` (3, H, W); computed once a run (`ImageErasing`), not once a batch."""
    out = []
    for k in objects:
        ys, xs = torch.nonzero(labels == k, as_tuple=True)
        y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
        mask = (labels[y0:y1, x0:x1] == k).float()  # (h_k, w_k)
        luma = background[:, y0:y1, x0:x1].mean(dim=0)  # (h_k, w_k)
        shading = luma / luma[mask > 0].mean().clamp_min(1e-3)  # (h_k, w_k)
        surface_colour = fill[:, ys, xs].mean(dim=1)  # (3,): what lies around the object
        surface = ((background - surface_colour[:, None, None]).abs() <= tolerance).all(dim=0)  # (H, W)
        out.append(PasteTemplate(mask, shading, surface))
    return out


def draw_true_index(mask: Tensor, u: Tensor) -> Tensor:
    """For each row of ``mask`` (N, M) bool, the index of one of its True entries, the floor(u * count)-th for
    ``u`` (N,) uniform in [0, 1): drawn uniformly among the row's True entries with one number a row (where
    `torch.multinomial` draws M); -1 for a row with none."""
    counts = mask.sum(dim=1)  # (N,)
    k = (u * counts).long().clamp(max=(counts - 1).clamp(min=0))  # (N,): which True entry, 0-based
    index = torch.searchsorted(mask.cumsum(dim=1), (k + 1)[:, None]).squeeze(1)  # (N,): the (k + 1)-th True
    return torch.where(counts > 0, index, -1)


def paste_static_objects(x: Tensor, background: Tensor, fill: Tensor, labels: Tensor, objects: list[int],
                         p: float, scale: tuple[float, float] = (0.75, 1.5), tolerance: float = 30 / 255,
                         avoid: Tensor | None = None, margin: float = 0.0,
                         generator: torch.Generator | None = None,
                         templates: list[PasteTemplate] | None = None) -> Tensor:
    """Static-object pasting, the converse of erasing: each object of ``objects`` (labels of ``labels``, (H, W)) is,
    with probability ``p`` in each image of ``x`` (B, 3, H, W, in [0, 1]), copied from ``background`` (3, H, W) to
    another place on the surface it lies on, its size scaled by a factor drawn from ``scale`` and its colour drawn
    anew (its shading, the object's luminance over its mean, times a uniform RGB colour). Its surface is where the
    background has the colour of what surrounds the object (its mean ``fill``, (3, H, W), within ``tolerance``): the
    table, not the robot or the floor; the copy's centre is drawn uniformly among the surface's pixels that the
    image shows (the image equals the still background there), and it is drawn only on such pixels: never over an
    arm or the cube, which differ from the background. So the policy meets things it never saw, anywhere on the
    table, near the task too, and learns to act the same. With ``avoid`` (K, 3) colours in [0, 1] and a
    ``margin`` > 0, each copy's colour is the first of `COLOUR_DRAWS` uniform draws at least ``margin`` (RGB
    distance) from every one of them (the farthest if none is): no copy looks like what the task moves.
    ``templates``: `paste_templates` of these arguments, when the caller keeps them (computed here otherwise).
    Draws from ``generator`` (None: torch's global RNG)."""
    b, _, h, w = x.shape
    kw = {"generator": generator, "device": x.device}
    templates = paste_templates(background, fill, labels, objects, tolerance) if templates is None else templates
    shown = ((x - background[None]).abs() <= tolerance).all(dim=1)  # (B, H, W): the background is visible
    out = x.clone()
    pasted = torch.rand(b, len(objects), **kw) < p  # (B, K)
    factors = scale[0] + (scale[1] - scale[0]) * torch.rand(b, len(objects), **kw)  # (B, K)
    if avoid is not None and len(avoid) and margin > 0:
        draws = torch.rand(b, len(objects), COLOUR_DRAWS, 3, **kw)  # (B, K, T, 3)
        far = torch.cdist(draws.flatten(0, 2), avoid.to(draws)).min(dim=1).values.view(draws.shape[:3])  # (B, K, T)
        pick = torch.where((far >= margin).any(dim=2), (far >= margin).int().argmax(dim=2), far.argmax(dim=2))
        colours = draws.gather(2, pick[..., None, None].expand(-1, -1, 1, 3))[:, :, 0]  # (B, K, 3)
    else:
        colours = torch.rand(b, len(objects), 3, **kw)  # (B, K, 3)
    where = torch.rand(b, len(objects), **kw)  # (B, K): which free pixel each copy's centre is
    for j, t in enumerate(templates):
        mask, shading, surface = (v.to(x.device) for v in (t.mask, t.shading, t.surface))
        free = (surface[None] & shown).flatten(1)  # (B, H * W)
        centres = draw_true_index(free, where[:, j]).tolist()  # (B,): -1 where nothing is free
        for i in torch.nonzero(pasted[:, j]).flatten().tolist():
            centre = centres[i]
            if centre < 0:
                continue
            size = [max(1, min(d, round(float(factors[i, j]) * d))) for d in mask.shape]
            m = torch.nn.functional.interpolate(mask[None, None], size=size, mode="nearest")[0, 0] > 0  # (h', w')
            s = torch.nn.functional.interpolate(shading[None, None], size=size, mode="nearest")[0, 0]  # (h', w')
            top = min(max(centre // w - size[0] // 2, 0), h - size[0])
            left = min(max(centre % w - size[1] // 2, 0), w - size[1])
            rows, cols = slice(top, top + size[0]), slice(left, left + size[1])
            draw = m & shown[i, rows, cols] & surface[rows, cols]  # (h', w')
            colour = (s[None] * colours[i, j, :, None, None]).clamp(0.0, 1.0).to(x.dtype)  # (3, h', w')
            out[i, :, rows, cols] = torch.where(draw[None], colour, out[i, :, rows, cols])
    return out


def jitter_brightness(x: Tensor, amount: float, generator: torch.Generator | None = None) -> Tensor:
    """Each image of ``x`` (B, 3, H, W, in [0, 1]) times its own factor drawn uniformly from [1 - amount,
    1 + amount], clipped to [0, 1]: the scene under a dimmer or brighter light. Draws from ``generator``."""
    factors = 1.0 + amount * (2.0 * torch.rand(x.shape[0], 1, 1, 1, generator=generator, device=x.device) - 1.0)
    return (x * factors.to(x.dtype)).clamp(0.0, 1.0)  # (B, 3, H, W)


class ImageErasing:
    """The erasing `ACTConfig.image_erasing` / `static_erasing` ask for, of a batch's OBS_IMAGE (B, 3, H, W)."""

    def __init__(self, rectangles: int = 0, rectangle_size: tuple[int, int] = (4, 12), static_p: float = 0.0,
                 static_objects: Any = None, paste_p: float = 0.0, brightness: float = 0.0,
                 paste_margin: float = 0.0) -> None:
        self.rectangles, self.rectangle_size, self.static_p = int(rectangles), tuple(rectangle_size), float(static_p)
        self.paste_p, self.brightness, self.paste_margin = float(paste_p), float(brightness), float(paste_margin)
        self.static_count, self.static_labels = 0, None
        if static_objects is not None:
            def chw(img):  # (H, W, 3) uint8 -> (3, H, W) in [0, 1]
                return torch.as_tensor(img).permute(2, 0, 1).float() / 255.0

            self.static_background, self.static_fill = chw(static_objects.background), chw(static_objects.fill)
            self.static_labels = torch.as_tensor(static_objects.labels).long()  # (H, W)
            self.static_count = int(static_objects.count)
            self.compact_objects = static_objects.compact()  # what pasting copies ...
            self.placed_colours = torch.as_tensor(static_objects.placed).float() / 255.0  # ... not in these colours
            self.paste_templates = paste_templates(self.static_background, self.static_fill, self.static_labels,
                                                   self.compact_objects)  # ... cut out once

    @classmethod
    def for_policy(cls, config: Any, static_objects: Any = None) -> ImageErasing | None:
        """The erasing of a policy config's training images (None if it erases none); ``static_objects``
        (`data.static_objects.StaticObjects`, found at the config's image size) when it asks for static erasing."""
        image_erasing, static_p = getattr(config, "image_erasing", 0), getattr(config, "static_erasing", 0.0)
        paste_p, brightness = getattr(config, "static_paste", 0.0), getattr(config, "brightness_jitter", 0.0)
        if config.input_mode != "image" or not (image_erasing or static_p or paste_p or brightness):
            return None
        if (static_p or paste_p) and static_objects is not None and \
                static_objects.labels.shape != tuple(config.image_size):
            raise ValueError(f"static objects found at {static_objects.labels.shape} but the policy's images are "
                             f"{tuple(config.image_size)}")
        return cls(image_erasing, config.image_erasing_size, static_p,
                   static_objects if static_p or paste_p else None, paste_p, brightness,
                   getattr(config, "static_paste_margin", 0.0))

    def __call__(self, batch: Mapping[str, Tensor], policy: Any = None) -> dict[str, Tensor]:
        """A copy of ``batch`` whose OBS_IMAGE is the erased image, float in [0, 1]. With a ``policy`` that takes
        a graph (Causal-ACT) and a batch without one, the policy's training graph is drawn first and put in the
        batch (GRAPH), as its loss would have drawn it before the erasing's draws: the random draws of a training
        step come in the order they did when the policy erased its own images."""
        if policy is not None and getattr(type(policy), "takes_graph", False) and batch.get(GRAPH) is None:
            batch = {**batch, GRAPH: policy.sample_graph(batch[OBS_QPOS].shape[0])}
        x = to_unit_range(batch[OBS_IMAGE])  # (B, 3, H, W)
        if self.rectangles:
            x = erase_rectangles(x, self.rectangles, self.rectangle_size)
        if (self.static_p or self.paste_p) and self.static_labels is None:
            raise ValueError("ACTConfig.static_erasing / static_paste need the demonstrations' static objects: "
                             "ImageErasing.for_policy(config, find_static_objects(...)) (the trainer does)")
        dev = x.device
        if self.static_p:
            x = erase_static_objects(x, self.static_background.to(dev), self.static_fill.to(dev),
                                     self.static_labels.to(dev), self.static_count, self.static_p)
        if self.paste_p:  # after the erasing: an object may go from its place and appear at another
            x = paste_static_objects(x, self.static_background.to(dev), self.static_fill.to(dev),
                                     self.static_labels.to(dev), self.compact_objects, self.paste_p,
                                     avoid=self.placed_colours.to(dev), margin=self.paste_margin,
                                     templates=self.paste_templates)
        if self.brightness:
            x = jitter_brightness(x, self.brightness)
        return {**batch, OBS_IMAGE: x}
