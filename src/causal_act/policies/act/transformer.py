"""ACT's transformer (DETR's): encoder and decoder layers with position embeddings added to the queries and keys
(never the values) of every attention, and the fixed 1D and 2D sine position embeddings."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from causal_act.policies.act.configuration import ACTConfig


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


def xavier_init_(module: nn.Module) -> None:
    for p in module.parameters():
        if p.dim() > 1:
            nn.init.xavier_uniform_(p)
