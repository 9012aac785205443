"""Generate meshes from point clouds with a trained run; every sample decodes.

An input mesh is normalized exactly as training data was (:func:`bptdata.io.load.load_mesh`,
:func:`bptdata.quantize.preprocess`, then 50k points sampled from the quantized mesh with
:func:`bptdata.points.sample_surface`); an ``.npy`` point cloud is centred and scaled the same way.
``num_points`` (4096) of them condition the model. Decoding runs with a KV cache and a
:class:`Grammar` that masks, at every step, each token that would make the stream fail
:func:`bptdata.codec.decode`: an offset before any block, a block not followed by an offset, a
patch-start before the current patch has three vertices, EOS at a bad place, a vertex that makes
a degenerate face, ids outside the vocabulary, and anything that could not be finished within
the length limit. So every sample decodes with the strict decoder.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..codec import decode, triangles_to_mesh
from ..constants import DEFAULT_VOCAB, NUM_POINTS
from ..dataset.write import write_bytes_atomic
from ..errors import named
from ..io.load import load_mesh
from ..points import sample_surface
from ..quantize import dequantize, normalize, preprocess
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


def _pick(logits, temperature: float, top_k, top_p, gen) -> torch.Tensor:
    """Next ids (B,) of logits (B, V): top-k, then top-p at temperature 1, then a draw from the
    softmax of what is left divided by ``temperature`` (the authors' order); 0 is greedy."""
    if temperature <= 0:
        return logits.argmax(-1)
    cols = None
    if top_k is not None and 0 < top_k < logits.size(-1):
        # the k best first: top-p and the draw then run over k columns, not the vocabulary
        logits, cols = torch.topk(logits, top_k, dim=-1)  # (B, k), descending
    logits = filter_logits(logits, None, top_p)
    pick = torch.multinomial(torch.softmax(logits / temperature, -1), 1, generator=gen)
    return (pick if cols is None else cols.gather(1, pick)).squeeze(-1)


@torch.no_grad()
def generate(
    model,
    points: torch.Tensor,
    max_tokens: int | None = None,
    temperature: float = 0.7,
    top_k: int | None = 50,
    top_p: float | None = 0.95,
    seed: int = 0,
    grammar: bool = True,
    prompt: torch.Tensor | None = None,
) -> list[np.ndarray]:
    """Sample BPT streams for a batch of point clouds, grammar-constrained by default.

    One loop for every model kind: ``model.encode_points`` once, then ``model.step`` over a
    :class:`~bptdata.train.model.KVCache` (the model puts its own start token first).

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
    seed : int
        Seed of the sampling: the same seed gives the same tokens on the same device.
    grammar : bool
        Mask every token that would make the stream fail :func:`bptdata.codec.decode`. Off, the
        draw is the authors' (ids past EOS are still masked: they are no codes) and a stream
        may not decode.
    prompt : (B, P) int64, optional
        Codes every stream starts with (returned with it).

    Returns
    -------
    list of B (T_i,) int32 arrays, prompt included, no EOS; with ``grammar`` each decodes.
    """
    B = points.shape[0]
    P = 0 if prompt is None else prompt.shape[1]
    limit = model.max_codes
    max_tokens = limit if max_tokens is None else min(max_tokens, limit)
    if max_tokens < P + 5:
        raise ValueError(f"max_tokens must be at least {P + 5} (the prompt, a face and EOS)")
    device = points.device
    gen = torch.Generator(device=device).manual_seed(seed)
    cond = model.encode_points(points)
    cache = model.new_cache(B, max_tokens + 1, dtype=cond.dtype)
    states = [Grammar(remaining=max_tokens) for _ in range(B)] if grammar else None
    done = [False] * B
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
    for _ in range(max_tokens - P):
        logits = model.step(idx, cond, cache).float()  # (B, V)
        if states:
            mask = np.stack([s.allowed(logits.size(-1)) for s in states])
            logits = logits.masked_fill(~torch.from_numpy(mask).to(device), float("-inf"))
        else:
            logits[:, EOS + 1 :] = float("-inf")
        nxt = _pick(logits, temperature, top_k, top_p, gen)
        for i, tok in enumerate(nxt.tolist()):
            if not done[i]:
                if states:
                    states[i].push(tok)
                done[i] = tok == EOS
                if not done[i]:
                    out[i].append(tok)
        if all(done):
            break
        idx = nxt.view(B, 1)
    return [np.asarray(t, dtype=np.int32) for t in out]


# ---------------------------------------------------------------------------- inputs


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """(N, 3) unit normals of a point cloud: PCA of the k nearest neighbours, facing outward."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    _, nn = cKDTree(p).query(p, k=min(k, len(p)))
    nb = p[nn] - p[nn].mean(axis=1, keepdims=True)  # (N, k, 3)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    normals = vecs[:, :, 0]  # eigenvector of the smallest eigenvalue
    flip = np.einsum("ni,ni->n", normals, p - p.mean(axis=0)) < 0
    normals[flip] *= -1
    return normals.astype(np.float32)


def input_points(
    path: str | os.PathLike, num_points: int = 4096, seed: int = 0, surface_points: int = NUM_POINTS
) -> np.ndarray:
    """The conditioning cloud of one input, normalized as training data was.

    Parameters
    ----------
    path : path-like
        A mesh file (anything :func:`bptdata.io.load.load_mesh` reads), or an ``.npy`` array of
        (N, 3) points or (N, 6) points and normals (normals are estimated when absent).
    num_points : int
        Points returned (the model's ``num_points``).
    seed : int
        Seed of the surface sampling and the pick.
    surface_points : int
        Points sampled from a mesh before picking (50k, as in training).

    Returns
    -------
    (num_points, 6) float32: xyz in the normalized frame and unit normals.

    Raises
    ------
    ValueError
        When the file is not a usable mesh or point cloud (the message names the file).
    """
    path = Path(path)
    rng = np.random.default_rng(seed)
    if path.suffix.lower() == ".npy":
        arr = np.load(path, allow_pickle=False)
        if arr.ndim != 2 or arr.shape[1] not in (3, 6) or len(arr) < 4:
            raise ValueError(f"{path}: a point cloud must be (N, 3) or (N, 6), got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"{path}: the point cloud holds non-finite values")
        xyz = normalize(arr[:, :3]).astype(np.float32)
        nrm = arr[:, 3:6] if arr.shape[1] == 6 else estimate_normals(xyz)
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    else:
        raw = load_mesh(path)
        q = preprocess(raw.vertices, raw.faces)
        if len(q.faces) == 0:
            raise ValueError(f"{path}: every face collapsed under quantization")
        xyz, nrm, _ = sample_surface(q.vertices, q.faces, surface_points, rng)
    pick = rng.choice(len(xyz), num_points, replace=len(xyz) < num_points)
    return np.concatenate([xyz[pick], nrm[pick]], axis=1).astype(np.float32)


def tokens_to_mesh(tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Strictly decode a stream into (vertices (V, 3) float32 in [-1, 1], faces (F, 3))."""
    v, f = triangles_to_mesh(decode(tokens))
    return dequantize(v), f


# ---------------------------------------------------------------------------- the command


def sample(
    run_dir,
    inputs: Sequence[str | os.PathLike],
    out_dir,
    temperature: float | None = None,
    top_k: int | None = 50,
    top_p: float | None = 0.95,
    max_tokens: int | None = None,
    seed: int = 0,
    batch_size: int = 8,
    step: int | None = None,
    device: str | None = None,
    log: Callable[[str], None] | None = None,
    grammar: bool = True,
) -> list[dict]:
    """Generate one mesh per input with a trained run; write ``<out_dir>/<input stem>.obj``.

    Parameters
    ----------
    run_dir : path
        A run folder of :func:`bptdata.train.train` (its latest checkpoint unless ``step``), or
        a release file (``bpt-8-16-500m.pt``; sampled the authors' way: temperature 0.5, fp16
        on CUDA, fp32 on CPU, the points rounded to fp16 as they store them).
    inputs : paths
        Mesh files or ``.npy`` point clouds (see :func:`input_points`).
    out_dir : path
        Where the OBJ files and ``samples.json`` (one entry per input) go.
    temperature, top_k, top_p : sampling (top-k 50, top-p 0.95 as the release; temperature
        0.7 as the paper for bptdata's model, 0.5 as the authors for theirs when None)
    max_tokens : int, optional
        Longest stream (EOS included); by default the model's (``max_codes``).
    seed : int
        Seed of the point sampling and the decoding.
    grammar : bool
        Mask tokens that would break the stream (on by default); off reproduces the authors'
        draw, and a stream that does not decode is an input's error.

    Returns
    -------
    One dict per input: ``input``, ``output`` (path or None), ``faces``, ``tokens``, ``error``.
    A failing input is reported there (and on ``log``) and never stops the others.
    """
    from .checkpoint import load_checkpoint

    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    from .guard import pick_device

    device = str(pick_device(device))  # a bad --device named before the model loads
    model, meta = load_checkpoint(run_dir, step, device)
    model.eval()
    release = meta["model"].get("kind") == "release"
    if temperature is None:
        temperature = 0.5 if release else 0.7
    cuda = torch.device(device).type == "cuda"
    if release:  # the authors' precision, encoder included (the real file's weights are bf16)
        model = model.half() if cuda else model.float()
    autocast = (
        torch.autocast(device_type="cuda", dtype=torch.bfloat16)
        if cuda and not release
        else contextlib.nullcontext()
    )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: list[dict] = []
    ready: list[tuple[dict, np.ndarray]] = []
    names: set[str] = set()
    for k, path in enumerate(inputs):
        res = {"input": str(path), "output": None, "faces": 0, "tokens": 0, "error": None}
        res["input_path"] = str(Path(path).resolve())  # where bptdata eval finds the reference
        results.append(res)
        name = Path(path).stem + ".obj"
        try:
            if name in names:
                raise ValueError(f"{path}: another input already writes {name}")
            names.add(name)
            pts = input_points(path, model.config.num_points, seed + k)
            if release:  # the authors store their 50k points as fp16
                pts = pts.astype(np.float16).astype(np.float32)
            res["output"] = str(out / name)
            ready.append((res, pts))
        except Exception as exc:  # one bad input never stops the others
            res["error"] = f"{type(exc).__name__}: {exc}"
            say(f"error: {res['error']}")

    def run(group: list[tuple[dict, np.ndarray]], batch_seed: int) -> None:
        pts = torch.from_numpy(np.stack([p for _, p in group])).to(
            device, next(model.parameters()).dtype
        )
        with autocast:
            streams = generate(
                model, pts, max_tokens, temperature, top_k, top_p, batch_seed, grammar
            )
        for (res, _), tokens in zip(group, streams):
            try:
                v, f = tokens_to_mesh(tokens)
                import trimesh

                trimesh.Trimesh(v, f, process=False).export(res["output"])
                res["faces"], res["tokens"] = int(len(f)), int(len(tokens))
                say(f"{res['input']} -> {res['output']}: {len(f)} faces, {len(tokens)} tokens")
            except OSError as exc:  # a full or read-only disk stops the run: every write fails
                raise named(exc, res["output"]) from exc
            except Exception as exc:
                res["error"], res["output"] = f"{type(exc).__name__}: {exc}", None
                say(f"error: {res['input']}: {res['error']}")

    for b in range(0, len(ready), batch_size):
        group = ready[b : b + batch_size]
        try:
            run(group, seed + b)
        except OSError:
            raise
        except Exception as exc:  # e.g. out of memory: retry one by one
            say(f"batch of {len(group)} failed ({type(exc).__name__}: {exc}); one at a time")
            for j, item in enumerate(group):
                try:
                    run([item], seed + b + j)
                except Exception as exc1:
                    item[0]["error"], item[0]["output"] = f"{type(exc1).__name__}: {exc1}", None
                    say(f"error: {item[0]['input']}: {item[0]['error']}")
    summary = {
        "run": str(run_dir),
        "step": meta["step"],
        "grammar": grammar,
        # what --no-grammar costs: streams the strict decoder refused
        "undecodable": sum((r["error"] or "").startswith("MalformedTokens") for r in results),
        "temperature": temperature,
        "top_k": top_k,
        "top_p": top_p,
        "seed": seed,
        "samples": results,
    }
    write_bytes_atomic((json.dumps(summary, indent=2) + "\n").encode(), out / "samples.json")
    return results
