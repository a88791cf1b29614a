"""Causal graphs over ACT's projected image feature map: shapes, expansion, sampling, storage encoding.

A Causal-ACT graph g is a binary array that multiplies the projected feature map x of shape (D, H', W')
(D = hidden_dim channels over an H' x W' spatial grid). It can be stored at several granularities; the
*compact* graph is what is sampled and searched over, the *expanded* graph is the (B or 1, D, H', W') float
mask the model applies:

=================  =====================  ===================================================================
granularity        compact shape          meaning of one bit
=================  =====================  ===================================================================
``"element"``      (D, H', W')            one entry of the feature map (the paper; 153,600 bits at 480x640)
``"token"``        (H', W')               one spatial cell, all D channels (one image token)
``"channel"``      (D,)                   one feature channel at every cell
``"grid:RxC"``     (R, C)                 a block of cells of an R x C partition of the H' x W' grid
``"patch:RxC"``    (R, C)                 one patch of an R x C grid of image patches, finer than the cells
                                          (R = a H', C = b W'; each cell holds a x b patches). Only for an
                                          image-site policy, whose graph blanks image patches (issue 27)
=================  =====================  ===================================================================

Grid blocks. The H' rows are split into R consecutive bands as evenly as possible, as `numpy.array_split`
does: the first H' mod R bands get ceil(H'/R) rows, the others floor(H'/R) (H'=15, R=4 gives 4, 4, 4, 3 rows;
W'=20, C=6 gives 4, 4, 3, 3, 3, 3 columns). Columns are split into C bands the same way. Every cell lies in
exactly one block.

Patches. A "patch:RxC" graph (R = a H', C = b W') has a bit per patch; cell (i, j) holds patches
(i a + p, j b + q), p < a, q < b. Its element-level expansion stores patch k = p b + q of each cell in the k-th
of a b equal groups of the cell's D channels (a b must divide D), so that the expanded mask, like every other,
says all there is to know about g (the model reads the patches back with `patch_grid`, and a cell counts as
kept when any of its patches is).

All functions here are pure (no policy, no simulator). They accept torch tensors or numpy arrays and return the
same kind, except `sample_graph` / `full_graph` which return torch tensors.
"""

from __future__ import annotations

import base64
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

GRANULARITIES = ("element", "token", "channel", "grid:RxC", "patch:RxC")
_GRID_RE = re.compile(r"^(grid|patch):(\d+)x(\d+)$")

FeatureShape = tuple[int, int, int]


# ----------------------------------------------------------------------------------------------------------
# Granularity and shapes.
# ----------------------------------------------------------------------------------------------------------
def parse_granularity(granularity: str) -> tuple[str, tuple[int, int] | None]:
    """("element" | "token" | "channel", None) or ("grid" | "patch", (R, C)). ValueError for anything else."""
    if granularity in ("element", "token", "channel"):
        return granularity, None
    m = _GRID_RE.match(granularity) if isinstance(granularity, str) else None
    if m is None:
        raise ValueError(
            f"graph granularity must be one of {list(GRANULARITIES)} (e.g. 'grid:3x4'); got {granularity!r}"
        )
    rows, cols = int(m.group(2)), int(m.group(3))
    if rows < 1 or cols < 1:
        raise ValueError(f"graph granularity {granularity!r}: grid rows and columns must be >= 1")
    return m.group(1), (rows, cols)


def _check_feature_shape(feature_shape: Sequence[int]) -> FeatureShape:
    fs = tuple(int(v) for v in feature_shape)
    if len(fs) != 3 or any(v < 1 for v in fs):
        raise ValueError(f"feature_shape must be (D, H', W') with positive sizes; got {tuple(feature_shape)!r}")
    return fs  # type: ignore[return-value]


def graph_shape(granularity: str, feature_shape: Sequence[int]) -> tuple[int, ...]:
    """Shape of the compact graph of `granularity` over a (D, H', W') feature map."""
    d, h, w = _check_feature_shape(feature_shape)
    kind, grid = parse_granularity(granularity)
    if kind == "element":
        return (d, h, w)
    if kind == "token":
        return (h, w)
    if kind == "channel":
        return (d,)
    rows, cols = grid  # type: ignore[misc]
    if kind == "patch":
        patch_split(granularity, feature_shape)  # validates R = a H', C = b W', a b | D
        return (rows, cols)
    if rows > h or cols > w:
        raise ValueError(
            f"graph granularity {granularity!r} needs R <= H' and C <= W', but the feature grid is {h}x{w}"
        )
    return (rows, cols)


def patch_split(granularity: str, feature_shape: Sequence[int]) -> tuple[int, int]:
    """(a, b): the patches per cell along rows and columns of a "patch:RxC" granularity (R = a H', C = b W')."""
    d, h, w = _check_feature_shape(feature_shape)
    kind, grid = parse_granularity(granularity)
    if kind != "patch":
        raise ValueError(f"patch_split needs a 'patch:RxC' granularity; got {granularity!r}")
    rows, cols = grid  # type: ignore[misc]
    if rows % h or cols % w:
        raise ValueError(f"graph granularity {granularity!r} must split each cell of the {h}x{w} feature grid "
                         f"into whole patches (R a multiple of {h}, C of {w})")
    a, b = rows // h, cols // w
    if d % (a * b):
        raise ValueError(f"graph granularity {granularity!r} has {a * b} patches a cell, which must divide the "
                         f"{d} feature channels")
    return a, b


def grid_band_index(n_cells: int, n_bands: int) -> np.ndarray:
    """(n_cells,) int: the band of each cell when n_cells are split into n_bands consecutive, near-equal bands."""
    if not 1 <= n_bands <= n_cells:
        raise ValueError(f"cannot split {n_cells} cells into {n_bands} bands (need 1 <= bands <= cells)")
    base, extra = divmod(n_cells, n_bands)
    sizes = [base + (1 if b < extra else 0) for b in range(n_bands)]  # the larger bands first
    return np.repeat(np.arange(n_bands), sizes)


def grid_block_slices(granularity: str, feature_shape: Sequence[int]) -> list[list[tuple[slice, slice]]]:
    """For a "grid:RxC" granularity: blocks[r][c] = (row slice, column slice) of the cells block (r, c) covers."""
    kind, grid = parse_granularity(granularity)
    if kind != "grid":
        raise ValueError(f"grid_block_slices needs a 'grid:RxC' granularity; got {granularity!r}")
    _, h, w = _check_feature_shape(feature_shape)
    graph_shape(granularity, feature_shape)  # validates R <= H', C <= W'
    rows, cols = grid  # type: ignore[misc]

    def bands(n: int, k: int) -> list[slice]:
        idx = grid_band_index(n, k)  # non-decreasing, so each band is a contiguous run
        return [slice(int(np.flatnonzero(idx == b)[0]), int(np.flatnonzero(idx == b)[-1]) + 1) for b in range(k)]

    rs, cs = bands(h, rows), bands(w, cols)
    return [[(r, c) for c in cs] for r in rs]


# ----------------------------------------------------------------------------------------------------------
# Validation and expansion.
# ----------------------------------------------------------------------------------------------------------
def split_batch(g: Any, shape: Sequence[int], name: str = "graph") -> tuple[int | None, tuple[int, ...]]:
    """Classify g's shape: `shape` (batch-shared -> None) or (B, *shape) (per-sample -> B).

    ValueError naming the expected and the received shape otherwise."""
    shape = tuple(shape)
    got = tuple(g.shape)
    if got == shape:
        return None, got
    if len(got) == len(shape) + 1 and got[1:] == shape:
        return got[0], got
    raise ValueError(
        f"{name} has shape {got}; expected {shape} (one graph for the batch) or (B, {', '.join(map(str, shape))})"
        " (one per sample)"
    )


def expand_graph(g: Any, granularity: str, feature_shape: Sequence[int]) -> Any:
    """Element-level float mask (B or 1, D, H', W') of a compact graph (`shape` or (B, *shape)).

    Returns a torch float tensor (on g's device; float32 unless g is already floating) for a torch input, a
    float32 numpy array otherwise."""
    d, h, w = _check_feature_shape(feature_shape)
    shape = graph_shape(granularity, feature_shape)
    is_torch = isinstance(g, Tensor)
    if not is_torch:
        g = np.asarray(g)
    b, _ = split_batch(g, shape)
    g = g[None] if b is None else g  # (B', *shape)
    g = (g if g.is_floating_point() else g.float()) if is_torch else g.astype(np.float32)
    kind, grid = parse_granularity(granularity)
    if kind == "element":
        out = g  # (B', D, H', W')
    elif kind == "token":
        out = g[:, None]  # (B', 1, H', W')
    elif kind == "channel":
        out = g[:, :, None, None]  # (B', D, 1, 1)
    elif kind == "patch":
        a, b = patch_split(granularity, feature_shape)
        n = g.shape[0]
        # (B', R, C) -> (B', a b, H', W'): group k = p b + q holds patch (i a + p, j b + q) of cell (i, j).
        if is_torch:
            groups = g.reshape(n, h, a, w, b).permute(0, 2, 4, 1, 3).reshape(n, a * b, h, w)
            out = groups.repeat_interleave(d // (a * b), dim=1)  # (B', D, H', W')
        else:
            groups = g.reshape(n, h, a, w, b).transpose(0, 2, 4, 1, 3).reshape(n, a * b, h, w)
            out = np.repeat(groups, d // (a * b), axis=1)  # (B', D, H', W')
    else:
        rows, cols = grid  # type: ignore[misc]
        ri, ci = grid_band_index(h, rows), grid_band_index(w, cols)
        if is_torch:
            ri_t = torch.as_tensor(ri, device=g.device)
            ci_t = torch.as_tensor(ci, device=g.device)
            out = g[:, ri_t[:, None], ci_t[None, :]][:, None]  # (B', 1, H', W')
        else:
            out = g[:, ri[:, None], ci[None, :]][:, None]  # (B', 1, H', W')
    target = (out.shape[0], d, h, w)
    if is_torch:
        return out.expand(target).contiguous()  # (B', D, H', W')
    return np.ascontiguousarray(np.broadcast_to(out, target))  # (B', D, H', W')


def patch_grid(g_expanded: Any, granularity: str) -> Any:
    """(B', 1, R, C) patch bits of an expanded "patch:RxC" graph (B', D, H', W'): the inverse of its expansion."""
    n, d, h, w = g_expanded.shape
    a, b = patch_split(granularity, (d, h, w))
    groups = g_expanded[:, :: d // (a * b)]  # (B', a b, H', W'): the first channel of each group
    if isinstance(groups, Tensor):
        return groups.reshape(n, a, b, h, w).permute(0, 3, 1, 4, 2).reshape(n, 1, h * a, w * b)
    return np.ascontiguousarray(groups.reshape(n, a, b, h, w).transpose(0, 3, 1, 4, 2).reshape(n, 1, h * a, w * b))


def refine_graph(cells: Any, granularity: str, feature_shape: Sequence[int]) -> np.ndarray:
    """A token graph (H', W') as a compact graph of `granularity` that keeps exactly the same cells: itself for
    "token", each cell's patches set to the cell's bit for "patch:RxC" (to start a finer search or anchor from a
    coarser one's g*). ValueError for other granularities or shapes."""
    _, h, w = _check_feature_shape(feature_shape)
    g = np.asarray(cells)
    if g.shape != (h, w):
        raise ValueError(f"refine_graph: expected a token graph of shape {(h, w)}; got {g.shape}")
    kind, _ = parse_granularity(granularity)
    if kind == "token":
        return g.copy()
    if kind != "patch":
        raise ValueError(f"refine_graph: a token graph refines to 'token' or 'patch:RxC', not {granularity!r}")
    a, b = patch_split(granularity, feature_shape)
    return np.kron(g, np.ones((a, b), dtype=g.dtype))  # (R, C)


def graph_to_cells(g_expanded: Any) -> Any:
    """(H', W') fraction of the graph's entries kept in each spatial cell (over channels, and over the batch
    if given) of an expanded (D, H', W') or (B, D, H', W') graph. For heatmaps."""
    if g_expanded.ndim not in (3, 4):
        raise ValueError(f"graph_to_cells expects (D, H', W') or (B, D, H', W'); got shape {tuple(g_expanded.shape)}")
    if isinstance(g_expanded, Tensor):
        g = g_expanded.float()
        return g.mean(dim=tuple(range(g.ndim - 2)))  # (H', W')
    g = np.asarray(g_expanded, dtype=np.float64)
    return g.mean(axis=tuple(range(g.ndim - 2))).astype(np.float32)  # (H', W')


def check_binary(g: Any, name: str = "graph") -> None:
    """ValueError unless every entry of g is 0 or 1."""
    arr = g.detach().cpu().numpy() if isinstance(g, Tensor) else np.asarray(g)
    if arr.size and not np.isin(arr, (0, 1)).all():
        bad = np.unique(arr[~np.isin(arr, (0, 1))])[:5]
        raise ValueError(f"{name} must be binary (0/1); found values such as {bad.tolist()}")


# ----------------------------------------------------------------------------------------------------------
# Sampling.
# ----------------------------------------------------------------------------------------------------------
def sample_graph(
    shape: Sequence[int],
    p: float = 0.5,
    generator: torch.Generator | None = None,
    batch: int | None = None,
) -> Tensor:
    """iid Bernoulli(p) graph, float32 on the CPU: `shape`, or (batch, *shape) when `batch` is given.

    generator None draws from torch's global RNG (so a training step seeded with torch.manual_seed draws the
    same graph when it is re-run or resumed)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"sample_graph: p must be in [0, 1]; got {p!r}")
    size = tuple(int(v) for v in shape) if batch is None else (int(batch), *map(int, shape))
    # Draw on the CPU: the CPU generator is the one the trainer seeds and checkpoints.
    return (torch.rand(size, generator=generator) < p).float()


def training_graph(shape: Sequence[int], p: float, p_max: float | None = None, batch: int | None = None,
                   generator: torch.Generator | None = None, anchor: Tensor | None = None,
                   anchor_mode: str = "union") -> Tensor:
    """A random training graph (CPU, float32): `shape`, or (batch, *shape) when `batch` is given. Bernoulli(p), or,
    with `p_max`, each graph first draws its own keep probability from [p, p_max]; with an `anchor` (`shape`),
    the anchor's bits are kept by every graph ("union") or the graph is a random part of it ("within")."""
    if p_max is None:
        g = sample_graph(shape, p, generator, batch=batch)
    else:  # each graph first draws its own keep probability from [p, p_max]
        n = 1 if batch is None else batch
        keep = p + (p_max - p) * torch.rand(n, generator=generator)  # (n,)
        u = torch.rand((n, *shape), generator=generator)  # (n, *shape)
        g = (u < keep.view(n, *([1] * len(shape)))).float()
        g = g if batch is not None else g[0]
    if anchor is not None and anchor_mode == "within":  # a random part of the anchor
        g = torch.minimum(g, anchor)
    elif anchor is not None:  # "union": the anchor's bits are kept by every graph
        g = torch.maximum(g, anchor)
    return g


def full_graph(shape: Sequence[int], batch: int | None = None) -> Tensor:
    """All-ones graph (keep everything), float32: `shape` or (batch, *shape)."""
    size = tuple(int(v) for v in shape) if batch is None else (int(batch), *map(int, shape))
    return torch.ones(size)


# ----------------------------------------------------------------------------------------------------------
# Compact text encoding (for JSONL traces).
# ----------------------------------------------------------------------------------------------------------
def pack_graph(g: Any) -> str:
    """Bit-packed, base64 text of a binary graph (C order). 153,600 bits -> 25,600 characters."""
    arr = g.detach().cpu().numpy() if isinstance(g, Tensor) else np.asarray(g)
    check_binary(arr)
    return base64.b64encode(np.packbits(arr.astype(np.uint8).ravel()).tobytes()).decode("ascii")


def unpack_graph(text: str, shape: Sequence[int]) -> np.ndarray:
    """Inverse of `pack_graph`: a uint8 array of `shape`."""
    shape = tuple(int(v) for v in shape)
    n = int(np.prod(shape))
    try:
        raw = np.frombuffer(base64.b64decode(text.encode("ascii"), validate=True), dtype=np.uint8)
    except (ValueError, TypeError, AttributeError) as exc:
        raise ValueError(f"packed graph is not valid base64: {exc}") from None
    if raw.size != (n + 7) // 8:
        raise ValueError(f"packed graph holds {raw.size * 8} bits; a graph of shape {shape} needs {n}")
    return np.unpackbits(raw, count=n).reshape(shape)
