"""The point encoder of the released BPT model: a Michelangelo-style perceiver.

Written from the authors' description of the release. Fourier features of xyz (frequencies 2^0..2^7, no pi)
with the normals go through ``input_proj``; 257 learned queries cross-attend once to them, then
self-attention blocks run over the queries and ``ln_post``. Heads are interleaved (keys, values
and queries split per head, not per projection). The shape model's other parts (KL projections,
its transformer, the geometry decoder) are in the released file but not in BPT's forward; they
are built (a strict load needs them) and frozen.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def box(**children: nn.Module) -> nn.Module:
    """A plain module holding ``children``: the release's key paths without a class per level."""
    m = nn.Module()
    for name, child in children.items():
        m.add_module(name, child)
    return m


class PerceiverMLP(nn.Module):
    def __init__(self, w: int):
        super().__init__()
        self.c_fc = nn.Linear(w, 4 * w)
        self.c_proj = nn.Linear(4 * w, w)

    def forward(self, x):
        return self.c_proj(F.gelu(self.c_fc(x)))


def _attend(q, k, v):
    """Softmax attention (B, H, T, D) in fp32 as the release encoder computes it."""
    return F.scaled_dot_product_attention(q.float(), k.float(), v.float()).to(q.dtype)


class PerceiverCross(nn.Module):
    """``q += c_proj(attn(c_q(ln_1 q), c_kv(ln_2 data)))``, ``q += mlp(ln_3 q)``."""

    def __init__(self, w: int, heads: int):
        super().__init__()
        self.heads = heads
        self.attn = box(
            c_q=nn.Linear(w, w, bias=False),
            c_kv=nn.Linear(w, 2 * w, bias=False),
            c_proj=nn.Linear(w, w),
        )
        self.ln_1, self.ln_2, self.ln_3 = nn.LayerNorm(w), nn.LayerNorm(w), nn.LayerNorm(w)
        self.mlp = PerceiverMLP(w)

    def forward(self, q, data):
        B, T, w = q.shape
        h = self.heads
        qh = self.attn.c_q(self.ln_1(q)).view(B, T, h, -1).transpose(1, 2)  # (B, H, T, D)
        kv = self.attn.c_kv(self.ln_2(data)).view(B, data.shape[1], h, -1)  # heads interleaved
        k, v = kv.transpose(1, 2).chunk(2, dim=-1)  # (B, H, N, D) each
        y = _attend(qh, k, v).transpose(1, 2).reshape(B, T, w)
        q = q + self.attn.c_proj(y)
        return q + self.mlp(self.ln_3(q))


class PerceiverBlock(nn.Module):
    """``x += c_proj(attn(c_qkv(ln_1 x)))``, ``x += mlp(ln_2 x)``; heads interleaved."""

    def __init__(self, w: int, heads: int):
        super().__init__()
        self.heads = heads
        self.attn = box(c_qkv=nn.Linear(w, 3 * w, bias=False), c_proj=nn.Linear(w, w))
        self.ln_1, self.ln_2 = nn.LayerNorm(w), nn.LayerNorm(w)
        self.mlp = PerceiverMLP(w)

    def forward(self, x):
        B, T, w = x.shape
        qkv = self.attn.c_qkv(self.ln_1(x)).view(B, T, self.heads, -1).transpose(1, 2)
        q, k, v = qkv.chunk(3, dim=-1)  # (B, H, T, D) each
        x = x + self.attn.c_proj(_attend(q, k, v).transpose(1, 2).reshape(B, T, w))
        return x + self.mlp(self.ln_2(x))


def release_fourier(xyz: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """(B, N, 3) to (B, N, 3 + 6 * num_freqs): ``[xyz, sin e, cos e]``, ``e = x * 2^k`` per axis
    (no pi, axis-major)."""
    freqs = 2.0 ** torch.arange(num_freqs, device=xyz.device, dtype=xyz.dtype)
    e = (xyz.unsqueeze(-1) * freqs).flatten(-2)  # (B, N, 3K): x*f_0..x*f_K-1, y*f_0..
    return torch.cat([xyz, e.sin(), e.cos()], dim=-1)


def perceiver(cfg) -> nn.Module:
    """``conditioner.point_encoder.model``, unused parts included (a strict load needs them);
    ``cfg`` a :class:`~bptdata.train.release.ReleaseConfig` (its ``enc_*`` and ``num_freqs``)."""
    w, h = cfg.enc_width, cfg.enc_heads
    encoder = box(
        input_proj=nn.Linear(6 + 6 * cfg.num_freqs, w),
        cross_attn=PerceiverCross(w, h),
        self_attn=box(resblocks=nn.ModuleList(PerceiverBlock(w, h) for _ in range(cfg.enc_layers))),
        ln_post=nn.LayerNorm(w),
    )
    encoder.query = nn.Parameter(torch.randn(cfg.enc_latents + 1, w) * 0.02)
    blocks = nn.ModuleList(PerceiverBlock(w, h) for _ in range(cfg.enc_decoder_layers))
    shape_model = box(
        encoder=encoder,
        pre_kl=nn.Linear(w, 2 * cfg.enc_embed_dim),
        post_kl=nn.Linear(cfg.enc_embed_dim, w),
        transformer=box(resblocks=blocks),
        geo_decoder=box(
            query_proj=nn.Linear(3 + 6 * cfg.num_freqs, w),
            cross_attn_decoder=PerceiverCross(w, h),
            ln_post=nn.LayerNorm(w),
            output_proj=nn.Linear(w, 1),
        ),
    )
    model = box(shape_model=shape_model)
    model.shape_projection = nn.Parameter(torch.randn(w, w) * 0.02)
    for name, p in model.named_parameters():  # never in BPT's forward: frozen (and DDP-safe)
        if not name.startswith("shape_model.encoder."):
            p.requires_grad_(False)
    return model
