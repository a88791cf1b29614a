"""Action Chunking Transformer (ACT, Zhao et al. 2023) in pure torch.

Architecture (B = batch, S = chunk size, D = hidden_dim, L = latent_dim, h x w = feature grid):

    CVAE encoder (training only):   [CLS, qpos, a_1..a_S]  --transformer encoder-->  CLS  -> (mu, logvar) -> z
    observation encoder:            [z token, qpos token, image tokens (h*w)]  --transformer encoder--> memory
    decoder:                        S learned queries  --transformer decoder over memory-->  linear -> actions

Image tokens come from a ResNet-18 truncated after `layer4` (or `layer3`), a 1x1 convolution to D channels and a
2D sine position embedding (DETR). The latent and qpos tokens have learned position embeddings. As in DETR/ACT,
position embeddings are added to the queries and keys (never the values) of every attention layer.

The network (`ACT`) is apart from the policy (`ACTPolicy`), as in LeRobot: the network sees only normalised
tensors; the policy's pre-processing z-scores qpos / actions (/ cube pose) with its own buffers
(`set_normalization`) and divides uint8 images by 255 and applies ImageNet mean/std, and its post-processing
un-normalises the predicted actions. All batch tensors given to the policy are RAW (un-normalised) values;
`forward` returns NORMALISED action predictions; `predict_chunk` returns un-normalised ones.

The model never imports the simulator: it only sees tensors.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torchvision
from safetensors.torch import load_file
from torch import Tensor, nn

from causal_act.policies.act.configuration import (
    BACKBONE_WEIGHTS_AUTO,
    CUBE_POSE_DIM,
    ACTConfig,
)
from causal_act.policies.factory import ACT_TYPE
from causal_act.policies.keys import ACTION, ACTION_IS_PAD, OBS_CUBE_POSE, OBS_IMAGE, OBS_QPOS

logger = logging.getLogger(__name__)

# The file torchvision itself caches ImageNet ResNet-18 weights under (ResNet18_Weights.IMAGENET1K_V1).
TORCHVISION_RESNET18_FILE = "resnet18-f37072fd.pth"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Lower bound on the per-dimension std used for z-scoring (dimensions that never move, e.g. the cube's
# quaternion, would otherwise divide by ~0).
MIN_STD = 1e-2


# ==========================================================================================================
# Feature masks.
# ==========================================================================================================
def as_float_tensor(mask: Any) -> Tensor:
    """A numpy or torch mask as a floating torch tensor (float32 unless it is floating already)."""
    m = mask if isinstance(mask, Tensor) else torch.as_tensor(np.asarray(mask))
    return m if m.is_floating_point() else m.float()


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


def check_feature_mask(mask: Tensor, full_shape: Sequence[int], name: str = "feature_mask", hint: str = "") -> None:
    """ValueError naming both shapes unless `mask` broadcasts to the feature map `full_shape` (B, D, H', W')."""
    full = tuple(int(v) for v in full_shape)
    try:
        ok = mask.ndim <= len(full) and torch.broadcast_shapes(mask.shape, full) == full
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(f"{name} of shape {tuple(mask.shape)} does not broadcast to the feature map {full}{hint}")


# ==========================================================================================================
# Backbone weights.
# ==========================================================================================================
def torchvision_resnet18_cache_path() -> Path:
    """Where torchvision caches the ImageNet ResNet-18 weights (this module never downloads them)."""
    return Path(torch.hub.get_dir()) / "checkpoints" / TORCHVISION_RESNET18_FILE


def find_backbone_weights(spec: str | None) -> Path | None:
    """The weights file named by `ACTConfig.backbone_weights`, or None when there is none on disk."""
    if spec is None:
        return None
    path = torchvision_resnet18_cache_path() if spec == BACKBONE_WEIGHTS_AUTO else Path(spec).expanduser()
    return path if path.is_file() else None


def resolve_backbone(config: ACTConfig) -> ACTConfig:
    """Decide `backbone_init` (and the matching `norm`) if the config leaves it open (None).

    Found weights -> backbone_init="imagenet", norm="frozen_bn", backbone_weights = the resolved path.
    No weights    -> backbone_init="scratch", norm="group_norm".
    Logs exactly one line saying which. A config whose backbone_init is already set is returned unchanged.
    """
    if config.backbone_init is not None:
        return config
    if not config.uses_image:
        # No image pathway: nothing to initialise. Keep the config self-consistent for the record.
        return config.replace(backbone_init="scratch", norm="group_norm", backbone_weights=None)
    path = find_backbone_weights(config.backbone_weights)
    if path is not None:
        logger.info("ACT backbone: ImageNet ResNet-18 weights from %s, frozen BatchNorm", path)
        return config.replace(backbone_init="imagenet", norm="frozen_bn", backbone_weights=str(path))
    looked_at = (
        "nothing (backbone_weights=None)"
        if config.backbone_weights is None
        else str(torchvision_resnet18_cache_path())
        if config.backbone_weights == BACKBONE_WEIGHTS_AUTO
        else config.backbone_weights
    )
    logger.warning(
        "ACT backbone: no ImageNet weights found (looked at %s); training ResNet-18 from scratch with GroupNorm",
        looked_at,
    )
    return config.replace(backbone_init="scratch", norm="group_norm")


def load_backbone_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Read a torchvision resnet18 state dict from a .safetensors or .pth file (tensors only, no pickles)."""
    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise RuntimeError(f"cannot read backbone weights file {path}: {exc}") from exc
    if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise RuntimeError(f"backbone weights file {path} does not hold a state dict of tensors")
    return dict(state)


# ==========================================================================================================
# Building blocks.
# ==========================================================================================================
class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters, all stored as buffers (nothing trains).

    y = (x - running_mean) / sqrt(running_var + eps) * weight + bias, folded into one scale and shift.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.num_features = num_features
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003
        # torchvision BatchNorm state dicts carry a counter this module has no use for.
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: Tensor) -> Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()  # (C,)
        shift = self.bias - self.running_mean * scale  # (C,)
        return x * scale.view(1, -1, 1, 1).to(x.dtype) + shift.view(1, -1, 1, 1).to(x.dtype)

    def extra_repr(self) -> str:
        return f"{self.num_features}, eps={self.eps}"


def _group_norm(num_channels: int, max_groups: int = 32) -> nn.GroupNorm:
    """GroupNorm with the largest number of groups <= max_groups that divides the channel count."""
    groups = math.gcd(num_channels, max_groups)
    return nn.GroupNorm(groups, num_channels)


class _ResNetAtWidth(torchvision.models.ResNet):
    """torchvision's ResNet with BasicBlocks and first-stage width w (torchvision fixes w = 64)."""

    def __init__(self, blocks: list[int], width: int, norm_layer) -> None:
        super().__init__(torchvision.models.resnet.BasicBlock, blocks, norm_layer=norm_layer)
        # Rebuild the stem and stages at the new width, then rerun torchvision's initialisation on them.
        self.inplanes = width
        self.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = norm_layer(width)
        self.layer1 = self._make_layer(torchvision.models.resnet.BasicBlock, width, blocks[0])
        for i, name in enumerate(("layer2", "layer3", "layer4"), start=1):
            setattr(self, name, self._make_layer(torchvision.models.resnet.BasicBlock, width * 2**i, blocks[i],
                                                 stride=2))
        self.fc = nn.Identity()
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)


class ResNetBackbone(nn.Module):
    """A torchvision ResNet (BasicBlocks) truncated after `backbone_layer`; submodule names match torchvision.

    resnet18 at width 64 is torchvision's resnet18 (ImageNet weights load into it); other depths or widths are
    assembled from torchvision's own BasicBlock the way `torchvision.models.ResNet` does it, with stage widths
    (w, 2w, 4w, 8w) for `backbone_width` w.
    """

    def __init__(self, config: ACTConfig) -> None:
        super().__init__()
        norm_layer = FrozenBatchNorm2d if config.norm == "frozen_bn" else _group_norm
        self.stage_names = ["layer1", "layer2", "layer3", "layer4"][
            : ["layer1", "layer2", "layer3", "layer4"].index(config.backbone_layer) + 1
        ]
        w, blocks = config.backbone_width, {"resnet18": [2] * 4, "resnet10": [1] * 4}[config.backbone]
        if (config.backbone, w) == ("resnet18", 64):
            resnet = torchvision.models.resnet18(weights=None, norm_layer=norm_layer)
        else:  # torchvision's ResNet at another width: its own BasicBlock and initialisation
            resnet = _ResNetAtWidth(blocks, w, norm_layer)
        self.conv1, self.bn1, self.relu, self.maxpool = resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool
        for name in self.stage_names:
            setattr(self, name, getattr(resnet, name))
        self.out_channels = config.backbone_channels

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # (B, w, H/4, W/4)
        for name in self.stage_names:
            x = getattr(self, name)(x)
        return x  # (B, C, H/stride, W/stride)

    def load_torchvision_weights(self, path: str | Path) -> None:
        """Load a torchvision resnet18 state dict, ignoring the classifier and the stages not kept."""
        state = load_backbone_state_dict(path)
        own = self.state_dict()
        kept = {k: v for k, v in state.items() if k.split(".")[0] in ("conv1", "bn1", *self.stage_names)}
        kept = {k: v for k, v in kept.items() if not k.endswith("num_batches_tracked")}
        missing = sorted(set(own) - set(kept))
        if missing:
            raise RuntimeError(f"backbone weights file {path} lacks key(s) {missing[:5]} (of {len(missing)})")
        for k, v in kept.items():
            if k in own and own[k].shape != v.shape:
                raise RuntimeError(
                    f"backbone weights file {path}: key {k!r} has shape {tuple(v.shape)}, "
                    f"the model expects {tuple(own[k].shape)}"
                )
        self.load_state_dict(kept, strict=True)


def sine_position_embedding_2d(
    height: int, width: int, dim: int, temperature: float = 10000.0, scale: float = 2 * math.pi
) -> Tensor:
    """DETR's normalised 2D sine position embedding: (dim, height, width), y in the first dim/2 channels."""
    eps = 1e-6
    n_feats = dim // 2
    y = torch.arange(1, height + 1, dtype=torch.float32)[:, None].expand(height, width)  # (H, W)
    x = torch.arange(1, width + 1, dtype=torch.float32)[None, :].expand(height, width)  # (H, W)
    y = y / (height + eps) * scale
    x = x / (width + eps) * scale
    i = torch.arange(n_feats, dtype=torch.float32)
    dim_t = temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / n_feats)  # (n_feats,)
    pos_x = x[..., None] / dim_t  # (H, W, n_feats)
    pos_y = y[..., None] / dim_t  # (H, W, n_feats)
    pos_x = torch.stack((pos_x[..., 0::2].sin(), pos_x[..., 1::2].cos()), dim=-1).flatten(-2)
    pos_y = torch.stack((pos_y[..., 0::2].sin(), pos_y[..., 1::2].cos()), dim=-1).flatten(-2)
    return torch.cat((pos_y, pos_x), dim=-1).permute(2, 0, 1).contiguous()  # (dim, H, W)


def sinusoid_table_1d(n_positions: int, dim: int) -> Tensor:
    """The transformer's fixed 1D sinusoid table: (n_positions, dim), sin on even and cos on odd channels."""
    pos = torch.arange(n_positions, dtype=torch.float64)[:, None]  # (N, 1)
    j = torch.arange(dim, dtype=torch.float64)[None, :]  # (1, dim)
    angle = pos / torch.pow(10000.0, 2 * torch.div(j, 2, rounding_mode="floor") / dim)  # (N, dim)
    table = torch.where(j.long() % 2 == 0, angle.sin(), angle.cos())
    return table.float()


def _activation(name: str) -> nn.Module:
    return nn.ReLU() if name == "relu" else nn.GELU()


def _with_pos(x: Tensor, pos: Tensor | None) -> Tensor:
    return x if pos is None else x + pos.to(x.dtype)


class _TransformerLayer(nn.Module):
    """What DETR's encoder and decoder layers share: self-attention (and, for the decoder, cross-attention, made
    here so that a seeded initialization draws its weights before the feed-forward's, as it always did), the
    feed-forward block, and a LayerNorm and a dropout for each of the first two sub-layers (``dropout`` is the
    feed-forward's own)."""

    def __init__(self, config: ACTConfig, cross_attention: bool) -> None:
        super().__init__()
        d, ff, p = config.hidden_dim, config.dim_feedforward, config.dropout
        self.self_attn = nn.MultiheadAttention(d, config.n_heads, dropout=p, batch_first=True)
        if cross_attention:
            self.cross_attn = nn.MultiheadAttention(d, config.n_heads, dropout=p, batch_first=True)
        self.linear1 = nn.Linear(d, ff)
        self.linear2 = nn.Linear(ff, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(p)
        self.dropout1 = nn.Dropout(p)
        self.dropout2 = nn.Dropout(p)
        self.activation = _activation(config.activation)
        self.pre_norm = config.pre_norm

    def _ff(self, x: Tensor) -> Tensor:
        return self.linear2(self.dropout(self.activation(self.linear1(x))))


class TransformerEncoderLayer(_TransformerLayer):
    """DETR-style encoder layer: position embedding added to the queries and keys of the self-attention."""

    def __init__(self, config: ACTConfig) -> None:
        super().__init__(config, cross_attention=False)

    def forward(
        self,
        x: Tensor,
        pos: Tensor | None = None,
        key_padding_mask: Tensor | None = None,
        n_out: int | None = None,
    ) -> Tensor:
        # x: (B, N, D); pos: (1 or B, N, D); key_padding_mask: (B, N) bool, True = ignore.
        # n_out: compute only the first n_out output tokens (they still attend to all N); None = all.
        q_end = x.shape[1] if n_out is None else n_out
        if self.pre_norm:
            h = self.norm1(x)
            qk = _with_pos(h, pos)
            attn = self.self_attn(qk[:, :q_end], qk, h, key_padding_mask=key_padding_mask, need_weights=False)[0]
            x = x[:, :q_end] + self.dropout1(attn)
            x = x + self.dropout2(self._ff(self.norm2(x)))
        else:
            qk = _with_pos(x, pos)
            attn = self.self_attn(qk[:, :q_end], qk, x, key_padding_mask=key_padding_mask, need_weights=False)[0]
            x = self.norm1(x[:, :q_end] + self.dropout1(attn))
            x = self.norm2(x + self.dropout2(self._ff(x)))
        return x  # (B, n_out or N, D)


class TransformerDecoderLayer(_TransformerLayer):
    """DETR-style decoder layer: query position added to self-attention q/k and to the cross-attention query;
    memory position added to the cross-attention keys."""

    def __init__(self, config: ACTConfig) -> None:
        super().__init__(config, cross_attention=True)
        self.norm3 = nn.LayerNorm(config.hidden_dim)  # the feed-forward sub-layer's (no random initialization)
        self.dropout3 = nn.Dropout(config.dropout)

    def forward(
        self,
        x: Tensor,
        memory: Tensor,
        query_pos: Tensor | None = None,
        memory_pos: Tensor | None = None,
        memory_key_padding_mask: Tensor | None = None,
    ) -> Tensor:
        # x: (B, S, D) queries; memory: (B, N, D); query_pos: (1 or B, S, D); memory_pos: (1 or B, N, D).
        k_mem = _with_pos(memory, memory_pos)
        if self.pre_norm:
            h = self.norm1(x)
            qk = _with_pos(h, query_pos)
            x = x + self.dropout1(self.self_attn(qk, qk, h, need_weights=False)[0])
            h = self.norm2(x)
            x = x + self.dropout2(
                self.cross_attn(
                    _with_pos(h, query_pos), k_mem, memory,
                    key_padding_mask=memory_key_padding_mask, need_weights=False,
                )[0]
            )
            x = x + self.dropout3(self._ff(self.norm3(x)))
        else:
            qk = _with_pos(x, query_pos)
            x = self.norm1(x + self.dropout1(self.self_attn(qk, qk, x, need_weights=False)[0]))
            x = self.norm2(
                x
                + self.dropout2(
                    self.cross_attn(
                        _with_pos(x, query_pos), k_mem, memory,
                        key_padding_mask=memory_key_padding_mask, need_weights=False,
                    )[0]
                )
            )
            x = self.norm3(x + self.dropout3(self._ff(x)))
        return x  # (B, S, D)


class TransformerEncoder(nn.Module):
    def __init__(self, config: ACTConfig, n_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList([TransformerEncoderLayer(config) for _ in range(n_layers)])
        # DETR: a final LayerNorm only in the pre-norm variant (post-norm layers already end with one).
        self.norm = nn.LayerNorm(config.hidden_dim) if config.pre_norm else nn.Identity()

    def forward(
        self,
        x: Tensor,
        pos: Tensor | None = None,
        key_padding_mask: Tensor | None = None,
        n_out: int | None = None,
    ) -> Tensor:
        # n_out: only the first n_out tokens of the LAST layer are computed (exact; e.g. the CVAE needs only
        # its CLS token, which saves most of one layer's work).
        for i, layer in enumerate(self.layers):
            x = layer(x, pos, key_padding_mask, n_out=n_out if i == len(self.layers) - 1 else None)
        return self.norm(x)  # (B, n_out or N, D)


class TransformerDecoder(nn.Module):
    def __init__(self, config: ACTConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList([TransformerDecoderLayer(config) for _ in range(config.n_decoder_layers)])
        self.norm = nn.LayerNorm(config.hidden_dim)
        # False reproduces ACT: its decoder returns the stack of per-layer (normed) outputs and ACT takes
        # element [0], i.e. the FIRST layer's output. Layers 1.. are built but cannot affect the result, so
        # they are not run at all here (same outputs and gradients, less compute).
        self.use_all_layers = config.use_all_decoder_layers

    def forward(
        self,
        x: Tensor,
        memory: Tensor,
        query_pos: Tensor | None = None,
        memory_pos: Tensor | None = None,
        memory_key_padding_mask: Tensor | None = None,
    ) -> Tensor:
        layers = self.layers if self.use_all_layers else self.layers[:1]
        for layer in layers:
            x = layer(x, memory, query_pos, memory_pos, memory_key_padding_mask)
        return self.norm(x)  # (B, S, D)


def _xavier_init_(module: nn.Module) -> None:
    for p in module.parameters():
        if p.dim() > 1:
            nn.init.xavier_uniform_(p)


# ==========================================================================================================
# The network.
# ==========================================================================================================
class ACT(nn.Module):
    """The ACT network (LeRobot's `ACT`): backbone, CVAE encoder, transformer and action head, on NORMALISED
    inputs. `ACTPolicy` wraps it with the normalisation, the loss, the optimizer groups and the backbone weights.

    `forward(obs, feature_mask)` takes a normalised observation batch: OBS_QPOS (B, state_dim) z-scored; for
    input_mode "image" OBS_IMAGE (B, 3, H, W) float, ImageNet-normalised; for "oracle" OBS_CUBE_POSE (B, 7)
    z-scored; ACTION (B, S, A) z-scored and ACTION_IS_PAD (B, S) when the CVAE encoder is to run. It returns
    the normalised action chunk and (mu, logvar). `feature_mask` (broadcastable to (B, D, H', W')) multiplies the
    projected image features.
    """

    def __init__(self, config: ACTConfig) -> None:
        super().__init__()
        self.config = config
        d = config.hidden_dim

        # --- CVAE encoder: [CLS, qpos, actions] -> (mu, logvar).
        if config.use_vae:
            self.vae_cls_embed = nn.Embedding(1, d)
            self.vae_qpos_proj = nn.Linear(config.state_dim, d)
            self.vae_action_proj = nn.Linear(config.action_dim, d)
            self.vae_encoder = TransformerEncoder(config, config.n_vae_encoder_layers)
            self.vae_latent_proj = nn.Linear(d, 2 * config.latent_dim)
            self.register_buffer(
                "vae_pos", sinusoid_table_1d(2 + config.chunk_size, d)[None], persistent=False
            )  # (1, 2 + S, D)

        # --- Observation tokens.
        self.latent_out_proj = nn.Linear(config.latent_dim, d)
        self.qpos_proj = nn.Linear(config.state_dim, d)
        if config.input_mode == "image":
            self.backbone = ResNetBackbone(config)
            self.input_proj = nn.Conv2d(self.backbone.out_channels, d, kernel_size=1)
            h, w = config.feature_grid()
            # Cached sine embedding of the image tokens, in token order (row-major over the grid).
            self.register_buffer(
                "image_pos", sine_position_embedding_2d(h, w, d).flatten(1).T.contiguous()[None], persistent=False
            )  # (1, h*w, D)
        elif config.input_mode == "oracle":
            self.cube_pose_proj = nn.Linear(CUBE_POSE_DIM, d)
        # Learned position embeddings of the non-image tokens: latent, qpos (+ cube pose for the oracle).
        n_extra = 3 if config.input_mode == "oracle" else 2
        self.token_pos_embed = nn.Embedding(n_extra, d)

        # --- Transformer and head.
        self.encoder = TransformerEncoder(config, config.n_encoder_layers)
        self.decoder = TransformerDecoder(config)
        self.query_embed = nn.Embedding(config.chunk_size, d)
        self.action_head = nn.Linear(d, config.action_dim)

        _xavier_init_(self.encoder)
        _xavier_init_(self.decoder)
        if config.use_vae:
            _xavier_init_(self.vae_encoder)

    def _backbone_input(self, image: Tensor) -> Tensor:
        """A normalised image (B, 3, H, W) in the backbone's memory format (channels_last if its weights are)."""
        if self.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last):
            image = image.contiguous(memory_format=torch.channels_last)
        return image

    def image_features(self, image: Tensor, feature_mask: Tensor | None = None) -> Tensor:
        """Projected (and optionally masked) feature map (B, D, H', W') of a normalised image (B, 3, H, W)."""
        feats = self.input_proj(self.backbone(self._backbone_input(image)))  # (B, D, H', W')
        if feature_mask is not None:
            check_feature_mask(feature_mask, feats.shape)
            feats = feats * feature_mask.to(device=feats.device, dtype=feats.dtype)
        return feats

    def encode_latent(self, qpos: Tensor, actions: Tensor, is_pad: Tensor) -> tuple[Tensor, Tensor]:
        """CVAE posterior from normalised qpos (B, state_dim) and actions (B, S, A): mu, logvar (B, L)."""
        b = qpos.shape[0]
        cls = self.vae_cls_embed.weight[None].expand(b, -1, -1)  # (B, 1, D)
        qpos_tok = self.vae_qpos_proj(qpos)[:, None]  # (B, 1, D)
        action_tok = self.vae_action_proj(actions)  # (B, S, D)
        x = torch.cat([cls.to(qpos_tok.dtype), qpos_tok, action_tok.to(qpos_tok.dtype)], dim=1)  # (B, 2+S, D)
        key_padding_mask = torch.cat(
            [torch.zeros(b, 2, dtype=torch.bool, device=is_pad.device), is_pad.bool()], dim=1
        )  # (B, 2+S)
        out = self.vae_encoder(x, self.vae_pos, key_padding_mask, n_out=1)  # (B, 1, D): the CLS token only
        stats = self.vae_latent_proj(out[:, 0]).float()  # (B, 2L)
        mu, logvar = stats.chunk(2, dim=-1)  # (B, L) each
        return mu, logvar

    def build_encoder_input(
        self, obs: Mapping[str, Tensor], qpos: Tensor, latent_token: Tensor, feature_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Tokens (B, N, D) and position embeddings (1 or B, N, D) of the observation encoder, from a normalised
        observation batch. Subclasses (Causal-ACT) may extend this to append tokens."""
        if feature_mask is not None and self.config.input_mode != "image":
            raise ValueError(f"feature_mask given but input_mode={self.config.input_mode!r} has no image features")
        qpos_token = self.qpos_proj(qpos)  # (B, D)
        tokens = [latent_token[:, None], qpos_token[:, None]]  # each (B, 1, D)
        pos = [self.token_pos_embed.weight[None]]  # (1, 2 or 3, D)
        if self.config.input_mode == "oracle":
            tokens.append(self.cube_pose_proj(obs[OBS_CUBE_POSE])[:, None])  # (B, 1, D)
        elif self.config.input_mode == "image":
            feats = self.image_features(obs[OBS_IMAGE], feature_mask)  # (B, D, H', W')
            tokens.append(feats.flatten(2).transpose(1, 2))  # (B, H'*W', D)
            pos.append(self.image_pos)  # (1, H'*W', D)
        dtype = tokens[-1].dtype  # bf16 under autocast
        x = torch.cat([t.to(dtype) for t in tokens], dim=1)  # (B, N, D)
        return x, torch.cat(pos, dim=1)  # (B, N, D), (1, N, D)

    def forward(
        self, obs: Mapping[str, Tensor], feature_mask: Tensor | None = None
    ) -> tuple[Tensor, tuple[Tensor | None, Tensor | None]]:
        """Normalised action chunk (B, S, A) and (mu, logvar) (None, None without the CVAE encoder).

        The CVAE encoder runs when `config.use_vae` and `obs` holds ACTION; z is then sampled in train mode and
        is the posterior mean in eval mode. Without actions z = 0."""
        qpos = obs[OBS_QPOS]  # (B, state_dim)
        b = qpos.shape[0]
        mu = logvar = None
        if self.config.use_vae and ACTION in obs:
            actions = obs[ACTION]  # (B, S, A)
            is_pad = obs.get(ACTION_IS_PAD)
            if is_pad is None:
                is_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
            mu, logvar = self.encode_latent(qpos, actions, is_pad)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu  # (B, L)
        else:
            z = qpos.new_zeros(b, self.config.latent_dim)  # (B, L)
        latent_token = self.latent_out_proj(z)  # (B, D)

        tokens, pos = self.build_encoder_input(obs, qpos, latent_token, feature_mask)  # (B, N, D)
        memory = self.encoder(tokens, pos)  # (B, N, D)
        queries = torch.zeros(b, self.config.chunk_size, self.config.hidden_dim, device=memory.device,
                              dtype=memory.dtype)  # (B, S, D)
        hs = self.decoder(queries, memory, self.query_embed.weight[None], pos)  # (B, S, D)
        return self.action_head(hs), (mu, logvar)  # (B, S, A)


# ==========================================================================================================
# The policy.
# ==========================================================================================================
# Prefix of the network's tensors in a policy's state dict ("network.backbone.conv1.weight"); checkpoints saved
# before the network was its own module (commit 98f7d75 and earlier) name them without it.
NETWORK_PREFIX = "network."


class ACTPolicy(nn.Module):
    """ACT policy: the `ACT` network plus what turns raw batches into its inputs and its outputs into actions.

    Pre-processing (`preprocess`) and post-processing (`postprocess`) are the one home of normalisation: qpos,
    actions (and the oracle's cube pose) are z-scored with the statistics the policy carries (`set_normalization`;
    persistent buffers, saved in checkpoints) and uint8 images are divided by 255 and ImageNet-normalised. The
    policy also holds the loss (`compute_loss`), the optimizer's parameter groups and the backbone's ImageNet
    weights. See the module docstring for the architecture and the batch conventions.

    Args:
        config: the configuration; if `config.backbone_init` is None it is resolved here (see
            `resolve_backbone`) and the resolved config is kept in `self.config`.
        load_backbone_weights: load the ImageNet weights when `backbone_init == "imagenet"`. Pass False when
            the weights will come from a checkpoint anyway (`load_checkpoint` does).
    """

    policy_type = ACT_TYPE
    config_class = ACTConfig
    network_class = ACT
    # Whether the policy takes a causal graph (Causal-ACT's): asked as `type(policy).takes_graph` or through
    # `causal_act.policies.factory.takes_graph(policy_type)`, never by the policy's name.
    takes_graph = False

    def __init__(self, config: ACTConfig, load_backbone_weights: bool = True) -> None:
        super().__init__()
        config = resolve_backbone(config)
        self.config = config

        # --- Normalisation buffers (persistent: saved in checkpoints). inf = "not set yet".
        # static_erasing's objects (set_static_objects): training state, moved with the model, never saved.
        for name in ("static_background", "static_fill", "static_labels"):
            self.register_buffer(name, None, persistent=False)
        self.static_count = 0
        self.register_buffer("qpos_mean", torch.full((config.state_dim,), math.inf))
        self.register_buffer("qpos_std", torch.full((config.state_dim,), math.inf))
        self.register_buffer("action_mean", torch.full((config.action_dim,), math.inf))
        self.register_buffer("action_std", torch.full((config.action_dim,), math.inf))
        if config.input_mode == "oracle":
            self.register_buffer("cube_pose_mean", torch.full((CUBE_POSE_DIM,), math.inf))
            self.register_buffer("cube_pose_std", torch.full((CUBE_POSE_DIM,), math.inf))
        if config.input_mode == "image":
            self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
            self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

        self.network = self.network_class(config)
        self._register_load_state_dict_pre_hook(self._upgrade_state_dict_hook)

        if config.input_mode == "image" and config.backbone_init == "imagenet" and load_backbone_weights:
            path = find_backbone_weights(config.backbone_weights)
            if path is None:
                raise FileNotFoundError(
                    "ACTConfig.backbone_init='imagenet' but no weights file was found for "
                    f"backbone_weights={config.backbone_weights!r}"
                )
            self.network.backbone.load_torchvision_weights(path)

    # ------------------------------------------------------------------------------------------------------
    # Checkpoints saved before the network was a submodule.
    # ------------------------------------------------------------------------------------------------------
    @classmethod
    def upgrade_state_dict(cls, state: dict[str, Tensor], prefix: str = "") -> dict[str, Tensor]:
        """A state dict in today's names: a checkpoint saved before the network was the `network` submodule
        names its tensors without NETWORK_PREFIX ("backbone.conv1.weight"); they get it. The normalisation
        buffers stay on the policy. Tensors are not copied or changed; a current state dict is returned as is."""
        own = {"qpos_mean", "qpos_std", "action_mean", "action_std", "cube_pose_mean", "cube_pose_std"}
        out = {}
        for key, value in state.items():
            name = key[len(prefix):] if key.startswith(prefix) else None
            if name is None or name in own or name.startswith(NETWORK_PREFIX):
                out[key] = value
            else:
                out[prefix + NETWORK_PREFIX + name] = value
        return out

    def _upgrade_state_dict_hook(self, state_dict, prefix, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003
        upgraded = self.upgrade_state_dict(dict(state_dict), prefix)
        state_dict.clear()
        state_dict.update(upgraded)

    # ------------------------------------------------------------------------------------------------------
    # Shapes and parameters.
    # ------------------------------------------------------------------------------------------------------
    def feature_shape(self) -> tuple[int, int, int]:
        """(D, H', W') of the projected image feature map (what `feature_mask` multiplies)."""
        if not self.config.uses_image:
            raise ValueError(f"input_mode={self.config.input_mode!r} has no image features")
        h, w = self.config.feature_grid()
        return self.config.hidden_dim, h, w

    def graph_mask(self, graph: Any) -> Tensor:
        """A caller's graph (numpy or torch) as the float `feature_mask` this policy multiplies into its feature
        map: checked once here (e.g. before any evaluation episode), its shape kept. ValueError if the policy
        reads no image or the graph does not broadcast to (1, D, H', W')."""
        if self.config.input_mode != "image":
            raise ValueError(f"a graph masks image features, but the policy's input_mode is {self.config.input_mode!r}")
        g = as_float_tensor(graph)
        check_feature_mask(g, (1, *self.feature_shape()), name="graph", hint=" of this policy")
        return g

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def optim_param_groups(self) -> list[dict[str, Any]]:
        """AdamW parameter groups: the backbone at `lr_backbone`, everything else at `lr`."""
        backbone, rest = [], []
        for name, p in self.network.named_parameters():
            if p.requires_grad:
                (backbone if name.startswith("backbone.") else rest).append(p)
        groups: list[dict[str, Any]] = [{"params": rest, "lr": self.config.lr}]
        if backbone:
            groups.append({"params": backbone, "lr": self.config.lr_backbone})
        return groups

    def make_optimizer(self) -> torch.optim.AdamW:
        # foreach: the same arithmetic as torch's per-tensor loop (bit-identical weights after 14 cpu-preset steps)
        # in a few multi-tensor kernels, 1.35x faster on the optimizer step (bench/optimizer_step.py). Not
        # fused: 4x faster on the step, but other arithmetic (it broke the bit-exact resume test, docs/benchmarks.md).
        return torch.optim.AdamW(
            self.optim_param_groups(),
            lr=self.config.lr,
            betas=self.config.betas,
            weight_decay=self.config.weight_decay,
            foreach=True,
        )

    # ------------------------------------------------------------------------------------------------------
    # Normalisation: pre- and post-processing.
    # ------------------------------------------------------------------------------------------------------
    def _norm_entries(self) -> dict[str, tuple[str, str, int]]:
        """batch key -> (mean buffer name, std buffer name, dim)."""
        entries = {
            OBS_QPOS: ("qpos_mean", "qpos_std", self.config.state_dim),
            ACTION: ("action_mean", "action_std", self.config.action_dim),
        }
        if self.config.input_mode == "oracle":
            entries[OBS_CUBE_POSE] = ("cube_pose_mean", "cube_pose_std", CUBE_POSE_DIM)
        return entries

    def set_normalization(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Set the z-score statistics: stats[key] = {"mean": (dim,), "std": (dim,)} for key in OBS_QPOS and
        ACTION (and OBS_CUBE_POSE for the oracle). Array-likes are accepted; std is clipped at >= 1e-2."""
        for key, (mean_name, std_name, dim) in self._norm_entries().items():
            if key not in stats:
                raise KeyError(f"set_normalization: stats lack {key!r} (have {sorted(stats)})")
            entry = stats[key]
            for stat in ("mean", "std"):
                if stat not in entry:
                    raise KeyError(f"set_normalization: stats[{key!r}] lacks {stat!r}")
                value = torch.as_tensor(entry[stat], dtype=torch.float32).flatten()
                if value.shape != (dim,):
                    raise ValueError(
                        f"set_normalization: stats[{key!r}][{stat!r}] has shape {tuple(value.shape)}, expected ({dim},)"
                    )
                if not torch.isfinite(value).all():
                    raise ValueError(f"set_normalization: stats[{key!r}][{stat!r}] is not finite")
                if stat == "std":
                    value = value.clamp_min(MIN_STD)
                buf = getattr(self, mean_name if stat == "mean" else std_name)
                buf.copy_(value.to(buf.device))

    def set_static_objects(self, objects) -> None:
        """The demonstrations' static objects (`data.static_objects.StaticObjects`) that ``static_erasing`` erases
        in training images. Training state, not weights: not saved with a checkpoint (the trainer finds them again
        from the same episodes when a run resumes)."""
        h, w = self.config.image_size
        if objects.labels.shape != (h, w):
            raise ValueError(f"set_static_objects: objects found at {objects.labels.shape} but the policy's images "
                             f"are {(h, w)}")
        dev = self.qpos_mean.device

        def chw(img):  # (H, W, 3) uint8 -> (3, H, W) in [0, 1]
            return torch.as_tensor(img, device=dev).permute(2, 0, 1).float() / 255.0

        self.static_background, self.static_fill = chw(objects.background), chw(objects.fill)  # (3, H, W)
        self.static_labels = torch.as_tensor(objects.labels, device=dev).long()  # (H, W)
        self.static_count = int(objects.count)

    def get_normalization(self) -> dict[str, dict[str, list[float]]]:
        """The statistics in `set_normalization`'s format (std already clipped), as lists for JSON."""
        return {
            key: {"mean": getattr(self, m).tolist(), "std": getattr(self, s).tolist()}
            for key, (m, s, _) in self._norm_entries().items()
        }

    def _check_normalization(self) -> None:
        if torch.isinf(self.qpos_mean).any() or torch.isinf(self.action_mean).any():
            raise RuntimeError("ACTPolicy normalization statistics are not set; call set_normalization(stats)")

    @staticmethod
    def _z(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
        return (x.float() - mean) / std

    def normalize_actions(self, actions: Tensor) -> Tensor:
        """Raw actions (B, S, A) z-scored (the network's targets), checked against the chunk's shape."""
        actions = self._z(actions, self.action_mean, self.action_std)
        expected = (self.config.chunk_size, self.config.action_dim)
        if actions.ndim != 3 or tuple(actions.shape[1:]) != expected:
            raise ValueError(f"batch[{ACTION!r}] must be (B, {expected[0]}, {expected[1]}); got {tuple(actions.shape)}")
        return actions

    def unnormalize_actions(self, actions: Tensor) -> Tensor:
        return actions.float() * self.action_std + self.action_mean

    def _preprocess_image(self, image: Tensor) -> Tensor:
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"batch[{OBS_IMAGE!r}] must be (B, 3, H, W); got shape {tuple(image.shape)}")
        if tuple(image.shape[-2:]) != tuple(self.config.image_size):
            raise ValueError(
                f"batch[{OBS_IMAGE!r}] is {tuple(image.shape[-2:])} but the config's image_size is "
                f"{tuple(self.config.image_size)}"
            )
        if image.dtype == torch.uint8:
            x = image.float() / 255.0
        elif image.is_floating_point():
            x = image.float()
        else:
            raise ValueError(f"batch[{OBS_IMAGE!r}] must be uint8 or float; got {image.dtype}")
        if self.training and self.config.image_erasing:  # an augmentation: training images only
            x = erase_rectangles(x, self.config.image_erasing, self.config.image_erasing_size)
        if self.training and self.config.static_erasing:  # the same, of the objects that never move
            if self.static_labels is None:
                raise ValueError("ACTConfig.static_erasing needs the demonstrations' static objects: "
                                 "set_static_objects(find_static_objects(...)) before training (the trainer does)")
            x = erase_static_objects(x, self.static_background, self.static_fill, self.static_labels,
                                     self.static_count, self.config.static_erasing)
        return (x - self.image_mean) / self.image_std  # (B, 3, H, W)

    def preprocess(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The network's inputs from a raw batch: qpos (and actions, cube pose) z-scored, the image scaled and
        ImageNet-normalised, each checked; ACTION_IS_PAD passed on. Keys the policy does not read are dropped."""
        self._check_normalization()
        if OBS_QPOS not in batch:
            raise KeyError(f"batch lacks {OBS_QPOS!r}")
        qpos = self._z(batch[OBS_QPOS], self.qpos_mean, self.qpos_std)  # (B, state_dim)
        if qpos.ndim != 2 or qpos.shape[1] != self.config.state_dim:
            raise ValueError(f"batch[{OBS_QPOS!r}] must be (B, {self.config.state_dim}); got {tuple(qpos.shape)}")
        obs = {OBS_QPOS: qpos}
        if self.config.use_vae and ACTION in batch:
            obs[ACTION] = self.normalize_actions(batch[ACTION])  # (B, S, A)
            if batch.get(ACTION_IS_PAD) is not None:
                obs[ACTION_IS_PAD] = batch[ACTION_IS_PAD]
        if self.config.input_mode == "oracle":
            if OBS_CUBE_POSE not in batch:
                raise KeyError(f"input_mode='oracle' needs batch[{OBS_CUBE_POSE!r}]")
            obs[OBS_CUBE_POSE] = self._z(batch[OBS_CUBE_POSE], self.cube_pose_mean, self.cube_pose_std)  # (B, 7)
        elif self.config.input_mode == "image":
            if OBS_IMAGE not in batch:
                raise KeyError(f"input_mode='image' needs batch[{OBS_IMAGE!r}]")
            obs[OBS_IMAGE] = self._preprocess_image(batch[OBS_IMAGE])  # (B, 3, H, W)
        return obs

    def postprocess(self, actions: Tensor) -> Tensor:
        """The network's normalised action chunk (B, S, A) in raw action units, float32."""
        return self.unnormalize_actions(actions)

    # ------------------------------------------------------------------------------------------------------
    # Forward.
    # ------------------------------------------------------------------------------------------------------
    def forward(
        self, batch: Mapping[str, Tensor], feature_mask: Tensor | None = None
    ) -> tuple[Tensor, tuple[Tensor | None, Tensor | None]]:
        """Predict a normalised action chunk from a raw batch.

        The CVAE encoder is used when `config.use_vae` and the batch holds ACTION (training / validation);
        z is then sampled in train mode and is the posterior mean in eval mode. Without actions z = 0.

        Returns:
            actions: (B, S, action_dim), normalised.
            (mu, logvar): (B, latent_dim) each, or (None, None) when the CVAE encoder was not used.
        """
        if feature_mask is not None and self.config.input_mode != "image":
            raise ValueError(f"feature_mask given but input_mode={self.config.input_mode!r} has no image features")
        return self.network(self.preprocess(batch), feature_mask)

    def compute_loss(
        self, batch: Mapping[str, Tensor], feature_mask: Tensor | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """Reconstruction loss (L1 or MSE, mean over the non-padded entries of the chunk) + kl_weight * KL.

        KL is ACT's: summed over latent dims, averaged over the batch. Returns (loss, {"l1"|"mse", "kl", "loss"}).
        """
        if ACTION not in batch:
            raise KeyError(f"compute_loss needs batch[{ACTION!r}]")
        pred, (mu, logvar) = self.forward(batch, feature_mask)
        target = self.normalize_actions(batch[ACTION])  # (B, S, A)
        is_pad = batch.get(ACTION_IS_PAD)
        if is_pad is None:
            valid = torch.ones(target.shape[:2], dtype=torch.float32, device=target.device)
        else:
            valid = (~is_pad.bool()).float()  # (B, S)
        diff = pred.float() - target  # (B, S, A)
        per_entry = diff.abs() if self.config.loss == "l1" else diff.square()
        n_valid = (valid.sum() * target.shape[-1]).clamp_min(1.0)
        recon = (per_entry * valid[..., None]).sum() / n_valid
        if mu is not None:
            kl = (-0.5 * (1 + logvar - mu.square() - logvar.exp())).sum(dim=-1).mean()
        else:
            kl = recon.new_zeros(())
        loss = recon + self.config.kl_weight * kl
        return loss, {self.config.loss: recon.item(), "kl": kl.item(), "loss": loss.item()}

    @torch.no_grad()
    def predict_chunk(self, batch: Mapping[str, Tensor], feature_mask: Tensor | None = None) -> Tensor:
        """Un-normalised action chunk (B, S, action_dim), float32, with z = 0 (actions in `batch` are ignored).

        Does not change train/eval mode: call `.eval()` first for inference without dropout."""
        obs = {k: v for k, v in batch.items() if k not in (ACTION, ACTION_IS_PAD)}
        pred, _ = self.forward(obs, feature_mask)
        return self.postprocess(pred)  # (B, S, A)
