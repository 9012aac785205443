"""The architecture of the authors' released BPT model (``bpt-8-16-500m.pt``), in bptdata's code.

Written from the authors' description of the release (x-transformers 1.26.6 semantics),
not from the authors' code. Module names follow the release's state_dict keys, so a state_dict
loads strictly and exports as it is. The decoder: codes get a token, an absolute position and a
type embedding (block, offset, patch-start block), a learned start vector without position goes
first; blocks of self-attention, cross-attention to the point features (with 4 learned memory
slots) and a GEGLU feed-forward, pre-norm; attention is qk-normalized at scale 10. The point
encoder is a Michelangelo-style perceiver: Fourier features of xyz with normals, 257 learned
queries cross-attend once, then self-attention blocks; latent 0 and latents 1.. are projected
separately to the context width. Codes are padded with -1; EOS is 5120; there is no BOS.

Generation shares :class:`~bptdata.train.model.KVCache` and the loop of
:func:`bptdata.train.decoding.generate`: :meth:`ReleaseModel.encode_points` once, then
:meth:`ReleaseModel.step`; the cross-attention keys and values are computed on the first step and
kept in the cache.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.utils.checkpoint

from ..config_table import bounded, choice
from ..constants import DEFAULT_VOCAB
from .model import EOS, IGNORE, KVCache, token_loss
from .release_encoder import box, perceiver, release_fourier

#: outputs of the release head: the 5120 BPT ids and EOS
NUM_LOGITS = DEFAULT_VOCAB.size + 1
#: the release's padding value of codes (targets equal to it are not scored)
PAD_CODE = -1
_SHAPE = "conditioner.point_encoder.model.shape_model."
_ENC = _SHAPE + "encoder."
#: the encoder's learned queries (enc_latents + 1, enc_width)
ENC_QUERY = _ENC + "query"
_NB = DEFAULT_VOCAB.offset_start  # 512: ids below are blocks
_PS = DEFAULT_VOCAB.patch_start  # 4608: ids from here to EOS are patch-start blocks


@dataclass
class ReleaseConfig:
    """Sizes of the release architecture; the defaults are the released 500M model's."""

    kind: str = choice("release", ("release",))
    dim: int = bounded(1024, low=1)  # decoder width
    depth: int = bounded(24, low=1)  # decoder blocks (three layer entries each)
    heads: int = bounded(16, low=1)
    # x-transformers' default; the authors' attn_dim_head never reaches it
    dim_head: int = bounded(64, low=1)
    # rows of the position embedding: the longest code stream
    max_seq_len: int = bounded(10000, low=6)
    mem_kv: int = 4  # learned memory slots of each cross-attention
    enc_width: int = bounded(768, low=1)
    enc_heads: int = bounded(12, low=1)
    enc_latents: int = bounded(256, low=1)  # learned queries besides the head query
    enc_layers: int = 8  # self-attention blocks BPT runs
    enc_decoder_layers: int = 16  # shape-model blocks present in the file but unused
    enc_embed_dim: int = bounded(64, low=1)  # the shape model's KL width (unused)
    cond_dim: int = bounded(1024, low=1)  # width of the context the decoder cross-attends to
    num_freqs: int = bounded(8, low=1)
    num_points: int = bounded(4096, low=1)  # points per sample fed to the encoder (of 50k)
    grad_checkpoint: bool = False  # recompute each block in backward, on GPU (memory)

    @property
    def block_size(self) -> int:
        """Longest sequence counted as bptdata's streams are: start, codes and EOS."""
        return self.max_seq_len + 1

    @classmethod
    def from_state_dict(cls, sd: dict, enc_heads: int | None = None, **extra) -> ReleaseConfig:
        """The sizes a release state_dict's shapes give (``enc_heads``: not in any shape, so
        from the file's config, else the release's 64-wide heads)."""

        def count(prefix: str) -> int:
            idx = {k[len(prefix) :].split(".")[0] for k in sd if k.startswith(prefix)}
            return len(idx)

        try:
            mem = sd["decoder.layers.1.1.mem_k"].shape  # (heads, mem, dim_head)
            width = sd[_ENC + "query"].shape[1]
            return cls(
                dim=sd["token_embed.weight"].shape[1],
                depth=count("decoder.layers.") // 3,
                heads=mem[0],
                dim_head=mem[2],
                max_seq_len=sd["abs_pos_emb.weight"].shape[0],
                mem_kv=mem[1],
                enc_width=width,
                enc_heads=enc_heads or max(1, width // 64),  # no shape holds it
                enc_latents=sd[_ENC + "query"].shape[0] - 1,
                enc_layers=count(_ENC + "self_attn.resblocks."),
                enc_decoder_layers=count(_SHAPE + "transformer.resblocks."),
                enc_embed_dim=sd[_SHAPE + "post_kl.weight"].shape[1],
                cond_dim=sd["conditioner.cond_proj.weight"].shape[0],
                num_freqs=(sd[_ENC + "input_proj.weight"].shape[1] - 6) // 6,
                **extra,
            )
        except KeyError as exc:
            raise ValueError(f"not a release-architecture state_dict: no key {exc}") from None

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------- the decoder


class QKNormAttention(nn.Module):
    """Attention with L2-normalized q and k at logit scale 10 (x-transformers' qk-norm).

    Self-attention when ``ctx_dim`` is None (causal, cached); else cross-attention to a
    context with ``mem`` learned key/value slots prepended.
    """

    def __init__(
        self, dim: int, heads: int, dim_head: int, ctx_dim: int | None = None, mem: int = 0
    ):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.cross = heads, ctx_dim is not None
        if self.cross:
            self.mem_k = nn.Parameter(torch.randn(heads, mem, dim_head))
            self.mem_v = nn.Parameter(torch.randn(heads, mem, dim_head))
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_k = nn.Linear(ctx_dim or dim, inner, bias=False)
        self.to_v = nn.Linear(ctx_dim or dim, inner, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        B, T, _ = x.shape
        return x.view(B, T, self.heads, -1).transpose(1, 2)  # (B, H, T, D)

    def context_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys (normalized) and values (B, H, mem + L, D) of a context (B, L, ctx_dim)."""
        B = ctx.shape[0]
        k = torch.cat([self.mem_k.expand(B, -1, -1, -1), self._split(self.to_k(ctx))], dim=2)
        v = torch.cat([self.mem_v.expand(B, -1, -1, -1), self._split(self.to_v(ctx))], dim=2)
        return F.normalize(k, dim=-1), v.to(k.dtype)

    def forward(self, x, ctx=None, cache: KVCache | None = None, layer: int = 0):
        q = F.normalize(self._split(self.to_q(x)), dim=-1)  # (B, H, T, D)
        if self.cross:
            if cache is None:
                k, v = self.context_kv(ctx)
            else:  # once per sample: the context does not change while decoding
                if cache.cross[layer] is None:
                    cache.cross[layer] = self.context_kv(ctx)
                k, v = cache.cross[layer]
            causal = False
        else:
            k = F.normalize(self._split(self.to_k(x)), dim=-1)
            v = self._split(self.to_v(x))
            causal = True
            if cache is not None:
                k, v, causal = cache.update(layer, k, v)
        y = F.scaled_dot_product_attention(q, k, v.to(q.dtype), is_causal=causal, scale=10.0)
        B, _, T, _ = y.shape
        return self.to_out(y.transpose(1, 2).reshape(B, T, -1))


class GEGLU(nn.Module):
    """``value * gelu(gate)`` of one projection to twice the hidden width (exact GELU)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.proj = nn.Linear(dim, 2 * hidden)

    def forward(self, x):
        value, gate = self.proj(x).chunk(2, dim=-1)
        return value * F.gelu(gate)


class FeedForward(nn.Module):
    def __init__(self, dim: int, mult: int = 4):
        super().__init__()
        self.ff = nn.Sequential(GEGLU(dim, mult * dim), nn.Identity(), nn.Linear(mult * dim, dim))

    def forward(self, x, ctx=None, cache=None, layer=0):
        return self.ff(x)


def _entry(dim: int, fn: nn.Module) -> nn.ModuleList:
    """One pre-norm layer entry: ``[ [LayerNorm], fn ]`` as the release's keys nest them."""
    return nn.ModuleList([nn.ModuleList([nn.LayerNorm(dim)]), fn])


# ---------------------------------------------------------------------------- the model


class ReleaseModel(nn.Module):
    """The released BPT model: ``model(points, codes)`` gives logits as the authors' forward.

    Parameters
    ----------
    cfg : ReleaseConfig
        Sizes (:meth:`ReleaseConfig.from_state_dict` reads them off a file).
    """

    def __init__(self, cfg: ReleaseConfig):
        super().__init__()
        self.config = cfg
        d = cfg.dim
        self.sp_block_embed = nn.Parameter(torch.randn(1, d) * 0.02)
        self.sos_token = nn.Parameter(torch.randn(d) * 0.02)
        self.block_embed = nn.Parameter(torch.randn(1, d) * 0.02)
        self.offset_embed = nn.Parameter(torch.randn(1, d) * 0.02)
        self.token_embed = nn.Embedding(NUM_LOGITS, d)
        self.abs_pos_emb = nn.Embedding(cfg.max_seq_len, d)
        self.conditioner = box(
            point_encoder=box(model=perceiver(cfg)),
            cond_head_proj=nn.Linear(cfg.enc_width, cfg.cond_dim),
            cond_proj=nn.Linear(cfg.enc_width, cfg.cond_dim),
        )
        layers = []
        for _ in range(cfg.depth):
            layers.append(_entry(d, QKNormAttention(d, cfg.heads, cfg.dim_head)))
            cross = QKNormAttention(d, cfg.heads, cfg.dim_head, cfg.cond_dim, cfg.mem_kv)
            layers.append(_entry(d, cross))
            layers.append(_entry(d, FeedForward(d)))
        self.decoder = box(layers=nn.ModuleList(layers), final_norm=nn.LayerNorm(d))
        self.to_logits = nn.Linear(d, NUM_LOGITS)
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Embedding)):
                nn.init.normal_(m.weight, std=0.02)

    @property
    def max_codes(self) -> int:
        """Longest stream :func:`~bptdata.train.decoding.generate` may produce, EOS included."""
        return self.config.max_seq_len

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def encode_points(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 6) points and normals -> (B, enc_latents + 1, cond_dim) context."""
        enc = self.conditioner.point_encoder.model.shape_model.encoder
        xyz, normals = points[..., :3], points[..., 3:6]
        feats = torch.cat([release_fourier(xyz, self.config.num_freqs), normals], dim=-1)
        data = enc.input_proj(feats.to(enc.input_proj.weight.dtype))  # (B, N, w)
        lat = enc.query.unsqueeze(0).expand(points.shape[0], -1, -1)  # (B, L + 1, w)
        lat = enc.cross_attn(lat, data)
        for block in enc.self_attn.resblocks:
            lat = block(lat)
        lat = enc.ln_post(lat)
        head = self.conditioner.cond_head_proj(lat[:, :1])
        return torch.cat([head, self.conditioner.cond_proj(lat[:, 1:])], dim=1)

    def embed_codes(self, codes: torch.Tensor, first: int = 0) -> torch.Tensor:
        """(B, T) codes (-1 padded) at code positions ``first..`` -> (B, T, dim)."""
        T = codes.shape[1]
        if first + T > self.config.max_seq_len:
            raise ValueError(f"{first + T} codes exceed max_seq_len {self.config.max_seq_len}")
        pos = torch.arange(first, first + T, device=codes.device)
        x = self.token_embed(codes.clamp(min=0)) + self.abs_pos_emb(pos)  # a pad reads row 0
        c = codes.unsqueeze(-1)
        x = x + (c >= 0) * (c < _NB) * self.block_embed
        x = x + (c >= _NB) * (c < _PS) * self.offset_embed
        return x + (c >= _PS) * (c < EOS) * self.sp_block_embed  # EOS and pads: no type

    def _block(self, x, ctx, cache: KVCache | None, b: int):
        for j in range(3):
            (norm,), fn = self.decoder.layers[3 * b + j]
            x = x + fn(norm(x), ctx, cache, b)
        return x

    def decode(self, x: torch.Tensor, ctx: torch.Tensor, cache: KVCache | None = None):
        """Decoder over embedded positions (B, T, dim) -> logits (B, T, 5121)."""
        ckpt = self.config.grad_checkpoint and self.training and cache is None and x.is_cuda
        for b in range(self.config.depth):
            if ckpt:
                x = torch.utils.checkpoint.checkpoint(
                    self._block, x, ctx, None, b, use_reentrant=False
                )
            else:
                x = self._block(x, ctx, cache, b)
        if cache is not None:
            cache.pos += x.shape[1]
        return self.to_logits(self.decoder.final_norm(x))

    def forward(
        self,
        points,
        codes=None,
        return_loss: bool = False,
        reduction: str = "mean",
        authors_pad: bool = True,
        idx=None,
        targets=None,
    ):
        """Logits (B, n + 1, 5121) of codes (B, n) int64 padded with -1; or the training loss.

        bptdata's trainer calls it with its own batch instead (keywords ``idx``, ``points``,
        ``targets``, as :class:`~bptdata.train.model.MeshTransformer` takes them) and gets
        ``(logits, loss)``: ``idx`` opens with BOS (the start vector's place) and is padded
        with PAD, ``targets`` ends with EOS and is IGNORE after it.

        Parameters
        ----------
        points : (B, N, 6) float
            xyz in the release frame (bounding box centred, longest side 1.9) and unit normals.
        codes : (B, n) int64
            BPT ids, right-padded with -1; no EOS (the loss writes it at the first pad).
        return_loss : bool
            Return the loss instead: EOS at the first pad, the codes without the last entry as
            input, all n + 1 entries as targets, cross-entropy ignoring -1.
        reduction : {"mean", "sum"}
            The loss per scored target, or summed (the trainer divides by the global count).
        authors_pad : bool
            Pad the appended target column with 0 as the authors do (their ``loss`` in
            ``small-io.pt`` needs it): each row shorter than the longest then also scores
            block 0 after its EOS. The trainer turns it off (-1: nothing after EOS is scored).
        """
        ctx = self.encode_points(points)
        if idx is not None:
            return self._batch_loss(ctx, idx, targets, reduction)
        if not return_loss:
            return self._logits(ctx, codes)
        B, n = codes.shape
        target = F.pad(codes, (0, 1), value=0 if authors_pad else PAD_CODE)  # (B, n + 1)
        target[torch.arange(B, device=codes.device), (codes != PAD_CODE).sum(1)] = EOS
        return token_loss(self._logits(ctx, target[:, :-1]), target, PAD_CODE, reduction)

    def _batch_loss(self, ctx, idx, targets, reduction: str):
        """(logits, loss) of a bptdata batch: the ids are the release's, BOS and PAD are not."""
        codes = idx[:, 1:].masked_fill(idx[:, 1:] >= NUM_LOGITS, PAD_CODE)  # BOS dropped
        logits = self._logits(ctx, codes)  # (B, T, 5121): start + codes
        return logits, token_loss(logits, targets, IGNORE, reduction)

    def _logits(self, ctx, codes):
        B = codes.shape[0]
        start = self.sos_token.view(1, 1, -1).expand(B, 1, -1)  # no position embedding
        return self.decode(torch.cat([start, self.embed_codes(codes)], dim=1), ctx)

    def loss(self, points: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """The authors' training loss (mean cross-entropy per scored target) of codes (B, n)."""
        return self(points, codes, return_loss=True)

    def new_cache(self, batch: int, max_len: int | None = None, dtype=None) -> KVCache:
        """A KV cache for ``max_len`` positions (the start included)."""
        cfg, p = self.config, self.sos_token
        n = max_len or cfg.max_seq_len
        return KVCache(cfg.depth, batch, cfg.heads, cfg.dim_head, n, p.device, dtype or p.dtype)

    @torch.no_grad()
    def step(self, codes: torch.Tensor, ctx: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """Logits (B, 5121) after ``codes`` (B, T), advancing ``cache``; at an empty cache the
        start vector goes first (``T`` may be 0 then)."""
        if cache.pos == 0:
            start = self.sos_token.view(1, 1, -1).expand(codes.shape[0], 1, -1)
            x = torch.cat([start, self.embed_codes(codes)], dim=1)
        else:
            x = self.embed_codes(codes, first=cache.pos - 1)
        return self.decode(x.to(cache.k[0].dtype), ctx, cache)[:, -1]
