"""One pass over a shard for :func:`bptdata.stats.compute.compute_stats`: sizes, the tokenizer
comparison and AVD sums, kept in a :class:`ShardState` that merges with others (additive sums and
bounded samples), so that shards can be read by parallel workers with the same result."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from .. import tokenizers as tk
from ..codec import encode
from ..dataset import DatasetError, columns_of
from .sketch import BottomK, Hist, sample_key

#: token budgets whose share of meshes is reported: the paper's 4k/8k windows, its 9600 context,
#: and 16k
TOKEN_LIMITS = {"4k": 4096, "8k": 8192, "9600": 9600, "16k": 16384}
#: per-mesh values kept for quantiles and the ratio-vs-faces plot (exact up to this many meshes)
RESERVOIR = 20_000
#: the tokenizer rows of the comparison table: the four of :data:`bptdata.tokenizers.TOKENIZERS`
#: on the reference order, plus vanilla and AMT on their own z-y-x order (see docs/stats.md)
COMPARISON = ("vanilla", "block", "amt", "bpt", "vanilla_zyx", "amt_zyx")
AVD_TOKENIZERS = ("vanilla", "amt", "bpt", "vanilla_zyx", "amt_zyx")
LABELS = {
    "vanilla": "vanilla (9 per face)",
    "block": "BPT block indexing only",
    "amt": "AMT (MeshAnything V2)",
    "bpt": "BPT",
    "vanilla_zyx": "vanilla, z-y-x order",
    "amt_zyx": "AMT, z-y-x order",
}
#: the paper's Table 1, for the side-by-side column
PAPER_RATIOS = {"vanilla": 1.00, "amt": 0.46, "bpt": 0.26}

# fixed histogram bins: 4 per octave from 1 to 2**24 for sizes, 0.01 wide for ratios
_SIZE_EDGES = np.unique(np.round(2.0 ** np.arange(0, 24.01, 0.25)))
_RATIO_EDGES = np.round(np.linspace(0.0, 1.0, 101), 2)


def zyx_order(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertex and face order of MeshGPT and MeshAnything V2 (its ``mesh_sort``).

    Vertices sorted by (z, y, x) of the file's axes, each face's corners sorted ascending, faces
    sorted by their corner triples.

    Returns
    -------
    vertices : (V, 3), faces : (F, 3) int64
    """
    v = np.asarray(vertices).reshape(-1, 3)
    order = np.lexsort((v[:, 0], v[:, 1], v[:, 2]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    f = np.sort(rank[np.asarray(faces, dtype=np.int64).reshape(-1, 3)], axis=1)
    f = f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))]
    return v[order], f


def compare_mesh(vertices: np.ndarray, faces: np.ndarray, tokens=None, max_t: int = 64) -> dict:
    """Token counts and AVD sums of every row of :data:`COMPARISON` for one mesh.

    Returns
    -------
    dict name -> (num_tokens, avd sums (max_t,) or None, avd counts (max_t,) or None)
    """
    out = {}
    tok = tk.tokenize(vertices, faces, tokens=tokens)
    zv, zf = zyx_order(vertices, faces)
    tok["vanilla_zyx"] = tk.vanilla(zv, zf)
    tok["amt_zyx"] = tk.amt(zv, zf)
    for name in COMPARISON:
        t = tok[name]
        pts = (
            (zv if name.endswith("_zyx") else vertices)[t.order] if name in AVD_TOKENIZERS else None
        )
        sums, counts = tk.avd_sums(pts, max_t) if pts is not None else (None, None)
        out[name] = (t.num_tokens, sums, counts)
    return out


class ShardState:
    """What one shard (or several, merged) contributes: additive sums and bounded samples."""

    def __init__(self, max_t: int, reservoir: int, samples: int):
        self.hists = {
            "faces": Hist(_SIZE_EDGES),
            "vertices": Hist(_SIZE_EDGES),
            "tokens": Hist(_SIZE_EDGES),
            "ratio": Hist(_RATIO_EDGES),
            "quality": Hist(_RATIO_EDGES),
        }
        self.per_mesh = BottomK(reservoir)  # (faces, vertices, tokens)
        self.quality = BottomK(reservoir)  # the quality score, same keys as per_mesh
        self.lowest = BottomK(samples)  # kept rows of the lowest quality: keys (quality, key)
        self.kept = BottomK(samples)
        self.within = Counter()
        self.totals = Counter()  # faces, vertices, tokens, rows
        self.cmp = Counter()  # compared, faces, errors, tokens:<name>
        self.cmp_ratio = {n: 0.0 for n in COMPARISON}
        self.avd_s = {n: np.zeros(max_t) for n in AVD_TOKENIZERS}
        self.avd_c = {n: np.zeros(max_t, dtype=np.int64) for n in AVD_TOKENIZERS}
        self.avd_m = {n: np.zeros(max_t) for n in AVD_TOKENIZERS}
        self.avd_mn = {n: np.zeros(max_t, dtype=np.int64) for n in AVD_TOKENIZERS}
        self.warnings: list[str] = []

    def merge(self, o: ShardState) -> None:
        for k, h in self.hists.items():
            h.merge(o.hists[k])
        self.per_mesh.merge(o.per_mesh)
        self.quality.merge(o.quality)
        self.lowest.merge(o.lowest)
        self.kept.merge(o.kept)
        self.within.update(o.within)
        self.totals.update(o.totals)
        self.cmp.update(o.cmp)
        for n in COMPARISON:
            self.cmp_ratio[n] += o.cmp_ratio[n]
        for n in AVD_TOKENIZERS:
            self.avd_s[n] += o.avd_s[n]
            self.avd_c[n] += o.avd_c[n]
            self.avd_m[n] += o.avd_m[n]
            self.avd_mn[n] += o.avd_mn[n]
        room = max(0, 5 - len(self.warnings))
        self.warnings.extend(o.warnings[:room])


def shard_state(
    shard: str,
    kind: str,
    *,
    compare: bool = True,
    max_t: int = tk.AVD_MAX_T,
    reservoir: int = RESERVOIR,
    samples: int = 24,
    batch_rows: int = 64,
    seed: int = 0,
    max_rows: int | None = None,
) -> ShardState:
    """The statistics of one shard's first ``max_rows`` rows (all when None), streamed."""
    shard = Path(shard)
    st = ShardState(max_t, reservoir, samples)
    cols = ["uid", "source", "vertices", "faces"] + (["tokens"] if kind == "train" else [])
    pf = pq.ParquetFile(shard)
    missing = [c for c in cols if c not in pf.schema_arrow.names]
    if missing:
        raise DatasetError(f"{shard}: no column(s) {missing} for a {kind} dataset")
    has_root = "root" in pf.schema_arrow.names  # not in datasets made before it was
    cols += ["root"] if has_root else []
    has_quality = "quality" in pf.schema_arrow.names  # likewise
    cols += ["quality"] if has_quality else []
    row0 = 0
    for batch in pf.iter_batches(batch_size=batch_rows, columns=cols):
        if max_rows is not None and row0 >= max_rows:
            break
        n = batch.num_rows if max_rows is None else min(batch.num_rows, max_rows - row0)
        c = columns_of(batch)
        verts, faces, toks = c["vertices"], c["faces"], c.get("tokens")
        uids, sources = c["uid"], c["source"]
        roots = c["root"] if has_root else [None] * batch.num_rows
        qual = c["quality"] if has_quality else [None] * batch.num_rows
        nf = np.zeros(n, np.int64)
        nv = np.zeros(n, np.int64)
        nt = np.zeros(n, np.int64)
        for i in range(n):
            v, f = verts[i], faces[i]
            t = toks[i] if toks is not None else encode(v, f)
            nf[i], nv[i], nt[i] = len(f), len(v), len(t)
            row = row0 + i
            key = sample_key(seed, shard.name, row)
            st.per_mesh.add(key, (int(nf[i]), int(nv[i]), int(nt[i])))
            item = {
                "uid": uids[i],
                "source": sources[i],
                "root": roots[i],
                "shard": shard.name,
                "row": row,
                "num_faces": int(nf[i]),
                "num_tokens": int(nt[i]),
            }
            st.kept.add(sample_key(seed, "kept", shard.name, row), item)
            qs = qual[i]
            if qs is not None and math.isfinite(qs):
                st.hists["quality"].add([qs])
                st.quality.add(key, qs)
                st.lowest.add((qs, key), {**item, "quality": qs})
            if compare and len(f):
                try:
                    res = compare_mesh(v, f, tokens=t, max_t=max_t)
                except ValueError as exc:  # stored tokens that do not match the mesh
                    st.cmp["errors"] += 1
                    if len(st.warnings) < 5:
                        st.warnings.append(f"{shard.name} row {row} {uids[i]}: not compared: {exc}")
                    continue
                st.cmp["compared"] += 1
                st.cmp["faces"] += len(f)
                for name, (n_tok, s, c) in res.items():
                    st.cmp["tokens:" + name] += n_tok
                    st.cmp_ratio[name] += n_tok / (9 * len(f))
                    if s is not None:
                        st.avd_s[name] += s
                        st.avd_c[name] += c
                        curve = tk.avd_curve(s, c)
                        ok = ~np.isnan(curve)
                        st.avd_m[name][ok] += curve[ok]
                        st.avd_mn[name] += ok
        st.hists["faces"].add(nf)
        st.hists["vertices"].add(nv)
        st.hists["tokens"].add(nt)
        has = nf > 0
        st.hists["ratio"].add(nt[has] / (9 * nf[has]))
        for label, lim in TOKEN_LIMITS.items():
            st.within[label] += int((nt <= lim).sum())
        st.totals.update(
            {"faces": int(nf.sum()), "vertices": int(nv.sum()), "tokens": int(nt.sum()), "rows": n}
        )
        row0 += batch.num_rows
    return st


def _shard_job(args: tuple) -> ShardState:
    shard, kind, kw = args
    return shard_state(shard, kind, **kw)


def shard_states(jobs: list[tuple], workers: int):
    """Per-shard states in shard order; with workers > 1, from a process pool (bounded window)."""
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield _shard_job(job)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    window = 2 * workers
    # fork, as bptdata.run.engine does: start-up stays cheap
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as pool:
        pending = [pool.submit(_shard_job, j) for j in jobs[:window]]
        nxt = len(pending)
        while pending:
            st = pending.pop(0).result()  # in shard order: merging is then deterministic
            if nxt < len(jobs):
                pending.append(pool.submit(_shard_job, jobs[nxt]))
                nxt += 1
            yield st
