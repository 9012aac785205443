"""The BPT mesh model: a decoder-only transformer over BPT tokens, conditioned on a point cloud.

Kept in one readable file in the manner of nanoGPT. The point encoder is a small perceiver
(learned latents cross-attend once to Fourier-embedded points with normals, then a few
self-attention layers over the latents); its output goes through a linear projection and a
LayerNorm (paper, section 4) and every decoder block cross-attends to it. Attention is torch's
``scaled_dot_product_attention`` (flash attention on GPU). Generation uses a :class:`KVCache`;
the sampling loop with its grammar mask lives in :mod:`bptdata.train.decoding`.

Sequences are ``[BOS, t_1, ..., t_n, EOS]`` with BPT ids ``t_i < 5120``, ``EOS = 5120``,
``BOS = 5121`` and ``PAD = 5122``; padding goes on the right, so no attention mask is needed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.utils.checkpoint

from ..config_table import bounded
from ..constants import VOCAB_SIZE

EOS = VOCAB_SIZE  # 5120: the first id past the BPT vocabulary
BOS = VOCAB_SIZE + 1
PAD = VOCAB_SIZE + 2
#: ids the model embeds: the BPT vocabulary, EOS, BOS, PAD
NUM_IDS = VOCAB_SIZE + 3
#: targets equal to this are not scored (padding)
IGNORE = -100


@dataclass
class ModelConfig:
    """Sizes of the model; the TOML configs' ``[model]`` table sets these fields."""

    n_layer: int = bounded(2, low=1)  # decoder blocks
    n_head: int = bounded(4, low=1)
    n_embd: int = bounded(64, low=1)
    # longest sequence incl. BOS and EOS (the paper's config: 10000)
    block_size: int = bounded(512, low=7)
    dropout: float = bounded(0.0, high=1, below=True)
    bias: bool = False
    # point encoder (perceiver)
    num_points: int = bounded(4096, low=1)  # points per sample fed to the encoder (paper: 4096)
    num_latents: int = bounded(64, low=1)
    enc_dim: int = bounded(64, low=1)
    enc_heads: int = bounded(4, low=1)
    enc_layers: int = 1  # self-attention layers over the latents
    fourier_freqs: int = bounded(8, low=1)  # sin/cos frequencies per coordinate
    grad_checkpoint: bool = False  # recompute each block's activations in backward (memory)

    @property
    def vocab_out(self) -> int:
        """Rows of the output head: NUM_IDS rounded up to a multiple of 64 (fast matmuls)."""
        return (NUM_IDS + 63) // 64 * 64

    def to_dict(self) -> dict:
        return asdict(self)


def token_loss(logits, targets, ignore: int, reduction: str = "mean") -> torch.Tensor:
    """Cross-entropy (in fp32) of logits (B, T, V) against targets (B, T), ``ignore`` unscored:
    the mean per scored token, or the sum (the trainer divides by the global count)."""
    loss = F.cross_entropy(
        logits.float().reshape(-1, logits.size(-1)),
        targets.reshape(-1),
        ignore_index=ignore,
        reduction="sum",
    )
    if reduction == "mean":
        loss = loss / (targets != ignore).sum().clamp(min=1)
    return loss


# ---------------------------------------------------------------------------- building blocks


class KVCache:
    """Keys and values of every decoder layer, preallocated for ``max_len`` positions.

    ``cross[i]`` holds layer ``i``'s keys/values of the point features, computed once.
    """

    def __init__(
        self, n_layer: int, batch: int, n_head: int, head_dim: int, max_len: int, device, dtype
    ):
        shape = (batch, n_head, max_len, head_dim)
        self.k = [torch.zeros(shape, device=device, dtype=dtype) for _ in range(n_layer)]
        self.v = [torch.zeros(shape, device=device, dtype=dtype) for _ in range(n_layer)]
        self.cross: list[tuple[torch.Tensor, torch.Tensor] | None] = [None] * n_layer
        self.pos = 0  # positions filled so far
        self.max_len = max_len

    def update(self, layer: int, k: torch.Tensor, v: torch.Tensor):
        """Store ``layer``'s new keys and values (B, H, T, D) at the next ``T`` positions.

        Returns every filled position's keys and values (B, H, pos + T, D) and whether attention
        over them is causal: a prefill into an empty cache is; one new token sees everything.
        The caller's model advances ``pos`` once per forward, after its last layer.
        """
        p, T = self.pos, k.shape[2]
        if p + T > self.max_len:
            raise ValueError(f"KV cache full: {p} + {T} > {self.max_len} positions")
        if T > 1 and p > 0:
            raise ValueError("prefill only into an empty cache, then one token at a time")
        self.k[layer][:, :, p : p + T] = k
        self.v[layer][:, :, p : p + T] = v
        return self.k[layer][:, :, : p + T], self.v[layer][:, :, : p + T], T > 1


class SelfAttention(nn.Module):
    """Causal multi-head self-attention, with an optional KV cache."""

    def __init__(self, dim: int, n_head: int, bias: bool, dropout: float):
        super().__init__()
        assert dim % n_head == 0
        self.n_head = n_head
        self.qkv = nn.Linear(dim, 3 * dim, bias=bias)
        self.proj = nn.Linear(dim, dim, bias=bias)
        self.dropout = dropout

    def forward(self, x, cache: KVCache | None = None, layer: int = 0, causal: bool = True):
        B, T, C = x.shape
        q, k, v = self.qkv(x).split(C, dim=2)
        q = q.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)  # (B, H, T, D)
        k = k.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        v = v.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        if cache is not None:
            k, v, prefill = cache.update(layer, k, v)
            causal = causal and prefill
        drop = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=causal)
        y = y.transpose(1, 2).contiguous().view(B, T, C)  # (B, T, C)
        return self.proj(y)


class CrossAttention(nn.Module):
    """Multi-head attention of ``x`` (B, T, C) to a context (B, L, C)."""

    def __init__(
        self, dim: int, n_head: int, bias: bool, dropout: float, ctx_dim: int | None = None
    ):
        super().__init__()
        self.n_head = n_head
        self.q = nn.Linear(dim, dim, bias=bias)
        self.kv = nn.Linear(ctx_dim or dim, 2 * dim, bias=bias)
        self.proj = nn.Linear(dim, dim, bias=bias)
        self.dropout = dropout

    def context_kv(self, ctx):
        B, L, _ = ctx.shape
        C = self.q.out_features
        k, v = self.kv(ctx).split(C, dim=2)
        k = k.view(B, L, self.n_head, C // self.n_head).transpose(1, 2)  # (B, H, L, D)
        v = v.view(B, L, self.n_head, C // self.n_head).transpose(1, 2)
        return k, v

    def forward(self, x, ctx=None, kv=None):
        B, T, C = x.shape
        k, v = kv if kv is not None else self.context_kv(ctx)
        q = self.q(x).view(B, T, self.n_head, C // self.n_head).transpose(1, 2)  # (B, H, T, D)
        drop = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=drop)
        return self.proj(y.transpose(1, 2).contiguous().view(B, T, C))


class MLP(nn.Module):
    def __init__(self, dim: int, bias: bool, dropout: float):
        super().__init__()
        self.fc = nn.Linear(dim, 4 * dim, bias=bias)
        self.proj = nn.Linear(4 * dim, dim, bias=bias)
        self.drop = nn.Dropout(dropout)

    def forward(self, x):
        return self.drop(self.proj(F.gelu(self.fc(x))))


class Block(nn.Module):
    """Pre-norm decoder block: causal self-attention, cross-attention to points, MLP."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.n_embd
        self.ln1 = nn.LayerNorm(d, bias=cfg.bias)
        self.attn = SelfAttention(d, cfg.n_head, cfg.bias, cfg.dropout)
        self.ln2 = nn.LayerNorm(d, bias=cfg.bias)
        self.cross = CrossAttention(d, cfg.n_head, cfg.bias, cfg.dropout)
        self.ln3 = nn.LayerNorm(d, bias=cfg.bias)
        self.mlp = MLP(d, cfg.bias, cfg.dropout)

    def forward(self, x, ctx, cache: KVCache | None = None, layer: int = 0):
        x = x + self.attn(self.ln1(x), cache, layer)
        if cache is not None:
            if cache.cross[layer] is None:
                cache.cross[layer] = self.cross.context_kv(ctx)
            x = x + self.cross(self.ln2(x), kv=cache.cross[layer])
        else:
            x = x + self.cross(self.ln2(x), ctx)
        return x + self.mlp(self.ln3(x))


# ---------------------------------------------------------------------------- point encoder


def fourier_features(xyz: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """(B, N, 3) coordinates to (B, N, 3 + 6 * num_freqs) [xyz, sin(2^k pi xyz), cos(...)]."""
    freqs = (2.0 ** torch.arange(num_freqs, device=xyz.device, dtype=xyz.dtype)) * math.pi
    x = xyz.unsqueeze(-1) * freqs  # (B, N, 3, K)
    x = x.flatten(-2)  # (B, N, 3K)
    return torch.cat([xyz, x.sin(), x.cos()], dim=-1)


class PointEncoder(nn.Module):
    """Perceiver over a point cloud: (B, N, 6) points + normals -> (B, num_latents, enc_dim)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.enc_dim
        self.num_freqs = cfg.fourier_freqs
        self.embed = nn.Linear(3 + 6 * cfg.fourier_freqs + 3, d)
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, d) * 0.02)
        self.ln_q = nn.LayerNorm(d)
        self.ln_kv = nn.LayerNorm(d)
        self.cross = CrossAttention(d, cfg.enc_heads, True, 0.0)
        self.ln_mlp = nn.LayerNorm(d)
        self.mlp = MLP(d, True, 0.0)
        self.layers = nn.ModuleList()
        for _ in range(cfg.enc_layers):
            self.layers.append(
                nn.ModuleDict(
                    {
                        "ln1": nn.LayerNorm(d),
                        "attn": SelfAttention(d, cfg.enc_heads, True, 0.0),
                        "ln2": nn.LayerNorm(d),
                        "mlp": MLP(d, True, 0.0),
                    }
                )
            )
        self.ln_out = nn.LayerNorm(d)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xyz, normals = points[..., :3], points[..., 3:6]
        h = self.embed(
            torch.cat([fourier_features(xyz, self.num_freqs), normals], dim=-1)
        )  # (B, N, d)
        lat = self.latents.unsqueeze(0).expand(points.shape[0], -1, -1)  # (B, L, d)
        lat = lat + self.cross(self.ln_q(lat), self.ln_kv(h))
        lat = lat + self.mlp(self.ln_mlp(lat))
        for layer in self.layers:
            lat = lat + layer["attn"](layer["ln1"](lat), causal=False)
            lat = lat + layer["mlp"](layer["ln2"](lat))
        return self.ln_out(lat)


# ---------------------------------------------------------------------------- the model


class MeshTransformer(nn.Module):
    """Point-cloud-conditioned decoder-only transformer over BPT tokens."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.config = cfg
        self.encoder = PointEncoder(cfg)
        # paper, section 4: linear projection and LayerNorm before cross-attention
        self.cond_proj = nn.Linear(cfg.enc_dim, cfg.n_embd)
        self.cond_ln = nn.LayerNorm(cfg.n_embd)
        self.wte = nn.Embedding(NUM_IDS, cfg.n_embd)
        self.wpe = nn.Embedding(cfg.block_size, cfg.n_embd)
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.head = nn.Linear(cfg.n_embd, cfg.vocab_out, bias=False)
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2 scaled init of residual projections
            if name.endswith("proj.weight") and name.startswith("blocks"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(3 * cfg.n_layer))

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def encode_points(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 6) points and normals -> (B, num_latents, n_embd) conditioning features."""
        return self.cond_ln(self.cond_proj(self.encoder(points)))

    def forward(
        self,
        idx,
        points=None,
        targets=None,
        cond=None,
        cache: KVCache | None = None,
        reduction: str = "mean",
    ):
        """Logits of the next token; the mean cross-entropy when ``targets`` is given.

        Parameters
        ----------
        idx : (B, T) int64
            Token ids (BOS first); with a cache, the tokens after those already in it.
        points : (B, N, 6) float, optional
            Conditioning points and normals (or pass ``cond`` from :meth:`encode_points`).
        targets : (B, T) int64, optional
            Next-token targets; ``IGNORE`` (-100) where nothing is scored.
        reduction : {"mean", "sum"}
            Loss per scored token, or summed (the trainer divides by the global token count).

        Returns
        -------
        logits : (B, T, vocab_out) float; only the last position when neither targets nor
            a multi-token input asks for more.
        loss : scalar tensor or None
        """
        B, T = idx.shape
        start = cache.pos if cache is not None else 0
        if start + T > self.config.block_size:
            raise ValueError(f"sequence of {start + T} exceeds block_size {self.config.block_size}")
        if cond is None:
            cond = self.encode_points(points)  # (B, L, C)
        pos = torch.arange(start, start + T, device=idx.device)
        x = self.drop(self.wte(idx) + self.wpe(pos))  # (B, T, C)
        for i, block in enumerate(self.blocks):
            if self.config.grad_checkpoint and self.training and cache is None:
                x = torch.utils.checkpoint.checkpoint(block, x, cond, use_reentrant=False)
            else:
                x = block(x, cond, cache, i)
        if cache is not None:
            cache.pos += T
        x = self.ln_f(x)
        if targets is None:
            return self.head(x[:, -1:]), None  # (B, 1, V)
        logits = self.head(x)  # (B, T, V)
        return logits, token_loss(logits, targets, IGNORE, reduction)

    def new_cache(self, batch: int, max_len: int | None = None, dtype=None) -> KVCache:
        cfg = self.config
        p = next(self.parameters())
        return KVCache(
            cfg.n_layer,
            batch,
            cfg.n_head,
            cfg.n_embd // cfg.n_head,
            max_len or cfg.block_size,
            p.device,
            dtype or p.dtype,
        )

    @property
    def max_codes(self) -> int:
        """Longest stream :func:`~bptdata.train.decoding.generate` may produce, EOS included."""
        return self.config.block_size - 1

    @torch.no_grad()
    def step(self, idx: torch.Tensor, cond: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """Logits (B, vocab_out) for the token after ``idx`` (B, T), advancing ``cache``; at an
        empty cache BOS goes first (``T`` may be 0 then)."""
        if cache.pos == 0:
            bos = torch.full((idx.shape[0], 1), BOS, dtype=idx.dtype, device=idx.device)
            idx = torch.cat([bos, idx], dim=1)
        logits, _ = self(idx, cond=cond, cache=cache)
        return logits[:, -1]
