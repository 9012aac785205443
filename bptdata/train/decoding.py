"""Sampling BPT streams: the grammar that keeps every stream decodable, and the decoding loop.

Decoding runs with a KV cache and a :class:`Grammar` that masks, at every step, each token that
would make the stream fail :func:`bptdata.codec.decode`: an offset before any block, a block not
followed by an offset, a patch-start before the current patch has three vertices, EOS at a bad
place, a vertex that makes a degenerate face, ids outside the vocabulary, and anything that
could not be finished within the length limit. So every sample decodes with the strict decoder.
Every row of a batch draws from its own generator (:func:`row_seed`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from ..constants import DEFAULT_VOCAB
from .model import EOS, PAD

_NB = DEFAULT_VOCAB.num_blocks  # 512
_OFF = DEFAULT_VOCAB.offset_start  # 512
_PS = DEFAULT_VOCAB.patch_start  # 4608
_NO = DEFAULT_VOCAB.num_offsets  # 4096
NUM_LOGITS = DEFAULT_VOCAB.size + 1  # the codes and EOS: the narrowest head (the release's)


# ---------------------------------------------------------------------------- grammar


@dataclass
class Grammar:
    """Decoder state of one stream, and the tokens that keep it decodable.

    ``remaining`` counts the tokens (EOS included) the stream may still emit.
    """

    remaining: int
    block: int | None = None  # current block id
    pending: bool = False  # the last token was a block and waits for its offset
    patch: list[int] = field(default_factory=list)  # vertex codes block * 4096 + offset
    started: bool = False
    done: bool = False

    def _need(self, pending: bool, n: int) -> int:
        """Tokens (EOS included) still needed to end validly from (pending, patch of n)."""
        if pending:
            return 1 + max(0, 3 - (n + 1)) + 1
        return max(0, 3 - n) + 1

    def allowed(self, width: int) -> np.ndarray:
        """(width,) bool: the ids that may come next (``width`` >= 5121, the logits' width)."""
        m = np.zeros(width, dtype=bool)
        if self.done:  # what follows is not kept: any id (PAD where the head has one)
            m[PAD if width > PAD else EOS] = True
            return m
        r, n = self.remaining, len(self.patch)
        if not self.pending and n >= 3:
            m[EOS] = True
        if self.block is not None and self._need(False, n + 1) <= r - 1:
            m[_OFF:_PS] = True
            # the new vertex may repeat neither the centre nor (from the second rim vertex
            # on) the previous vertex: faces (c, r_i, r_i+1) must have three distinct corners
            bad = self.patch[:1] + (self.patch[-1:] if n >= 2 else [])
            for v in bad:
                if v // _NO == self.block:
                    m[_OFF + v % _NO] = False
        if not self.pending:
            if self._need(True, n) <= r - 1:
                m[:_NB] = True
            if self.started and n >= 3 and self._need(True, 0) <= r - 1:
                m[_PS : DEFAULT_VOCAB.size] = True
        return m

    def push(self, tok: int) -> None:
        """Advance the state by one (allowed) token."""
        if self.done:
            return
        self.remaining -= 1
        if tok == EOS:
            self.done = True
        elif tok < _NB:
            self.block, self.pending, self.started = tok, True, True
        elif tok >= _PS:
            self.block, self.pending, self.patch = tok - _PS, True, []
        else:
            self.patch.append(self.block * _NO + tok - _OFF)
            self.pending = False


# ---------------------------------------------------------------------------- decoding


def filter_logits(logits: torch.Tensor, top_k: int | None, top_p: float | None) -> torch.Tensor:
    """Keep the ``top_k`` largest and the smallest set with probability >= ``top_p``; (B, V)."""
    if top_k is not None and 0 < top_k < logits.size(-1):
        kth = torch.topk(logits, top_k, dim=-1).values[:, -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    if top_p is not None and 0 < top_p < 1:
        sorted_logits, order = torch.sort(logits, descending=True, dim=-1)
        probs = torch.softmax(sorted_logits, dim=-1)
        drop = probs.cumsum(-1) - probs > top_p  # the first token always stays
        sorted_logits = sorted_logits.masked_fill(drop, float("-inf"))
        logits = torch.full_like(logits, float("-inf")).scatter(-1, order, sorted_logits)
    return logits


def _pick(logits, temperature: float, top_k, top_p, gens) -> torch.Tensor:
    """Next ids (B,) of logits (B, V): top-k, then top-p at temperature 1, then a draw from the
    softmax of what is left divided by ``temperature`` (the authors' order), row ``i`` from
    generator ``gens[i]``; 0 is greedy."""
    if temperature <= 0:
        return logits.argmax(-1)
    cols = None
    if top_k is not None and 0 < top_k < logits.size(-1):
        # the k best first: top-p and the draw then run over k columns, not the vocabulary
        logits, cols = torch.topk(logits, top_k, dim=-1)  # (B, k), descending
    logits = filter_logits(logits, None, top_p)
    probs = torch.softmax(logits / temperature, -1)
    pick = torch.cat([torch.multinomial(p, 1, generator=g) for p, g in zip(probs, gens)])
    pick = pick.view(-1, 1)
    return (pick if cols is None else cols.gather(1, pick)).squeeze(-1)


def row_seed(seed: int, identity: str) -> int:
    """The seed of one input's sample: from the run's ``seed`` and the input's identity, so a
    sample depends on nothing else in the command."""
    digest = hashlib.sha256(f"{seed}:{identity}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1  # torch seeds are below 2**63


class Streams(list):
    """What :func:`generate` returns: one (T_i,) int32 array per row (a list), and ``stops``,
    why each row ended: ``"eos"`` (the model chose EOS), ``"max_tokens"`` (the ``max_tokens``
    asked for was reached) or ``"context"`` (the model's longest stream was reached)."""

    stops: list[str]


@torch.no_grad()
def generate(
    model,
    points: torch.Tensor,
    max_tokens: int | None = None,
    temperature: float = 0.7,
    top_k: int | None = 50,
    top_p: float | None = 0.95,
    seed: int | Sequence[int] = 0,
    grammar: bool = True,
    prompt: torch.Tensor | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Streams:
    """Sample BPT streams for a batch of point clouds, grammar-constrained by default.

    One loop for every model kind: ``model.encode_points`` once, then ``model.step`` over a
    :class:`~bptdata.train.model.KVCache` (the model puts its own start token first). Every
    row draws from its own generator, so a row's tokens do not depend on the other rows.

    Parameters
    ----------
    model : MeshTransformer or ReleaseModel (anything with ``max_codes``, ``encode_points``,
        ``new_cache`` and ``step``)
    points : (B, N, 6) float
        Points and normals in the model's frame.
    max_tokens : int, optional
        Longest stream, EOS (and the prompt) included; at most, and by default, ``max_codes``.
    temperature : float
        0 decodes greedily.
    top_k, top_p : optional
        Top-k, then nucleus filtering (at temperature 1), after the grammar mask (None or 0
        turns one off).
    seed : int or sequence of B ints
        Seeds of the rows' generators (an int: row ``i`` gets ``row_seed(seed, str(i))``).
    grammar : bool
        Mask every token that would make the stream fail :func:`bptdata.codec.decode`. Off, the
        draw is the authors' (ids past EOS are still masked: they are no codes) and a stream
        may not decode.
    prompt : (B, P) int64, optional
        Codes every stream starts with (returned with it).
    progress : callable, optional
        Called after every decoding step with (tokens generated per row so far, rows done).

    Returns
    -------
    :class:`Streams`: B (T_i,) int32 arrays, prompt included, no EOS (with ``grammar`` each
    decodes), and ``stops``, each row's reason to end.
    """
    B = points.shape[0]
    P = 0 if prompt is None else prompt.shape[1]
    limit = model.max_codes
    max_tokens = limit if max_tokens is None else min(max_tokens, limit)
    if max_tokens < P + 5:
        raise ValueError(f"max_tokens must be at least {P + 5} (the prompt, a face and EOS)")
    at_limit = "context" if max_tokens == limit else "max_tokens"
    seeds = [row_seed(seed, str(i)) for i in range(B)] if isinstance(seed, int) else list(seed)
    if len(seeds) != B:
        raise ValueError(f"{len(seeds)} seeds for {B} rows")
    device = points.device
    gens = [torch.Generator(device=device).manual_seed(s) for s in seeds]
    cond = model.encode_points(points)
    cache = model.new_cache(B, max_tokens + 1, dtype=cond.dtype)
    states = [Grammar(remaining=max_tokens) for _ in range(B)] if grammar else None
    done = [False] * B
    stops = [at_limit] * B
    out: list[list[int]] = [[] for _ in range(B)]
    if prompt is None:
        idx = torch.zeros((B, 0), dtype=torch.long, device=device)
    else:
        idx = prompt.to(device)
        for i, row in enumerate(prompt.tolist()):
            for tok in row:
                if states and not states[i].allowed(NUM_LOGITS)[tok]:
                    raise ValueError(f"prompt row {i}: token {tok} breaks the stream")
                if states:
                    states[i].push(tok)
                out[i].append(tok)
    for t in range(max_tokens - P):
        logits = model.step(idx, cond, cache).float()  # (B, V)
        only_eos = [False] * B
        if states:
            mask = np.stack([s.allowed(logits.size(-1)) for s in states])
            only_eos = [bool(m[EOS] and m.sum() == 1) for m in mask]  # the limit forces EOS
            logits = logits.masked_fill(~torch.from_numpy(mask).to(device), float("-inf"))
        else:
            logits[:, EOS + 1 :] = float("-inf")
        nxt = _pick(logits, temperature, top_k, top_p, gens)
        for i, tok in enumerate(nxt.tolist()):
            if not done[i]:
                if states:
                    states[i].push(tok)
                done[i] = tok == EOS
                if done[i]:
                    stops[i] = at_limit if only_eos[i] else "eos"
                else:
                    out[i].append(tok)
        if progress is not None:
            progress(t + 1, sum(done))
        if all(done):
            break
        idx = nxt.view(B, 1)
    streams = Streams(np.asarray(t, dtype=np.int32) for t in out)
    streams.stops = stops
    return streams
