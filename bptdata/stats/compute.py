"""Dataset statistics: outcomes, size distributions, compression ratios, tokenizer comparison, AVD.

:func:`compute_stats` streams a meshes dataset (``bptdata ingest``) or a training dataset
(``bptdata tokenize``) batch by batch. Everything it keeps is either additive (counters, fixed-bin
histograms, per-lag distance sums) or bounded (bottom-k samples by a seeded hash of each row's
place: per-mesh values, and rows for thumbnails), so its memory does not grow with the dataset,
and shards can be read by parallel workers with the same result. The result is a plain
JSON-serializable dict; :mod:`bptdata.stats.terminal` prints it as tables and
:mod:`bptdata.stats.report` turns it into an HTML page.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import tokenizers as tk
from ..codec import encode
from ..dataset import REJECTS, DatasetError, columns_of, load_manifest, shard_paths, verify_shard
from .sketch import BottomK, Hist, sample_key, summarize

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


def _input_kind(manifest: dict, schema: pa.Schema | None) -> str:
    kind = manifest.get("kind")
    if kind in ("meshes", "train"):
        return kind
    if schema is not None:
        return "train" if "tokens" in schema.names else "meshes"
    return "meshes"


class _State:
    """What one shard (or several, merged) contributes: additive sums and bounded samples."""

    def __init__(self, max_t: int, reservoir: int, samples: int):
        self.hists = {
            "faces": Hist(_SIZE_EDGES),
            "vertices": Hist(_SIZE_EDGES),
            "tokens": Hist(_SIZE_EDGES),
            "ratio": Hist(_RATIO_EDGES),
        }
        self.per_mesh = BottomK(reservoir)  # (faces, vertices, tokens)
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

    def merge(self, o: _State) -> None:
        for k, h in self.hists.items():
            h.merge(o.hists[k])
        self.per_mesh.merge(o.per_mesh)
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
) -> _State:
    """The statistics of one shard's first ``max_rows`` rows (all when None), streamed."""
    shard = Path(shard)
    st = _State(max_t, reservoir, samples)
    cols = ["uid", "source", "vertices", "faces"] + (["tokens"] if kind == "train" else [])
    pf = pq.ParquetFile(shard)
    missing = [c for c in cols if c not in pf.schema_arrow.names]
    if missing:
        raise DatasetError(f"{shard}: no column(s) {missing} for a {kind} dataset")
    has_root = "root" in pf.schema_arrow.names  # not in datasets made before it was
    cols += ["root"] if has_root else []
    row0 = 0
    for batch in pf.iter_batches(batch_size=batch_rows, columns=cols):
        if max_rows is not None and row0 >= max_rows:
            break
        n = batch.num_rows if max_rows is None else min(batch.num_rows, max_rows - row0)
        c = columns_of(batch)
        verts, faces, toks = c["vertices"], c["faces"], c.get("tokens")
        uids, sources = c["uid"], c["source"]
        roots = c["root"] if has_root else [None] * batch.num_rows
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
            st.kept.add(
                sample_key(seed, "kept", shard.name, row),
                {
                    "uid": uids[i],
                    "source": sources[i],
                    "root": roots[i],
                    "shard": shard.name,
                    "row": row,
                    "num_faces": int(nf[i]),
                    "num_tokens": int(nt[i]),
                },
            )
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


def _shard_job(args: tuple) -> _State:
    shard, kind, kw = args
    return shard_state(shard, kind, **kw)


def _states(jobs: list[tuple], workers: int):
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


def _verify(root: Path, manifest: dict, limit: int | None) -> None:
    """Check the shards ``limit`` reads, and the rejects table, against the manifest."""
    left = limit
    for s in manifest["shards"]:
        if left is not None and left <= 0:
            break
        if s.get("sha256"):
            verify_shard(root / s["path"], s["sha256"], manifest)
        left = None if left is None else left - int(s.get("rows") or 0)
    rej = manifest.get("rejects")
    if isinstance(rej, dict) and rej.get("sha256") and (root / REJECTS).exists():
        verify_shard(root / REJECTS, rej["sha256"], manifest)


def compute_stats(
    dataset_dir: str | os.PathLike,
    *,
    compare: bool = True,
    max_t: int = tk.AVD_MAX_T,
    reservoir: int = RESERVOIR,
    samples: int = 24,
    reject_samples: int = 6,
    batch_rows: int = 64,
    seed: int = 0,
    limit: int | None = None,
    workers: int = 1,
    verify: bool = True,
) -> dict:
    """Statistics of a meshes or training dataset, streaming its shards.

    Parameters
    ----------
    dataset_dir : path-like
        A finished dataset folder (``manifest.json``, shards, ``rejects.parquet``).
    compare : bool
        Also run the comparison tokenizers (:data:`COMPARISON`) and AVD@t on every kept mesh
        (the slow part: AMT is a per-face Python loop, AVD@t is 64 distances per vertex).
    max_t : int
        AVD@t is computed for t = 1..max_t.
    reservoir : int
        Per-mesh values kept for quantiles and scatter plots (exact up to this many meshes).
    samples, reject_samples : int
        Kept rows, and rejects per reason, sampled uniformly for thumbnails.
    batch_rows : int
        Rows per Arrow batch read; memory is bounded by this many meshes plus the samples
        (per worker).
    seed : int
        Seed of the samples (each row's sample key hashes the seed and the row's place).
    limit : int, optional
        Read only the first ``limit`` kept rows (a quick look at a huge dataset).
    workers : int
        Processes reading shards in parallel; the result is the same for any number.
    verify : bool
        Check each shard read, and the rejects table, against the sha256 of the manifest first
        (one more pass over bytes the statistics read anyway, far cheaper than the statistics).

    Returns
    -------
    dict
        JSON-serializable: ``dataset``, ``kind``, ``counts`` (manifest and what was read, per
        reason and per stage), ``totals``, ``ratio`` (total and per-mesh), ``distributions``
        (faces, vertices, tokens, ratio), ``token_limits``, ``tokenizers`` (the comparison
        table), ``avd`` (curves), ``scatter`` (faces vs ratio sample), ``samples`` (where
        sampled kept rows live; sampled rejects), ``warnings``.

    Raises
    ------
    DatasetError
        When the folder is not a finished dataset, a shard lacks the columns needed, or a
        shard or the rejects table is damaged (named, with what to do).
    """
    root = Path(dataset_dir)
    manifest = load_manifest(root)
    shards = shard_paths(root)
    if verify:
        _verify(root, manifest, limit)
    warnings: list[str] = []
    schema = pq.read_schema(shards[0]) if shards else None
    kind = _input_kind(manifest, schema)

    kw = dict(
        compare=compare,
        max_t=max_t,
        reservoir=reservoir,
        samples=samples,
        batch_rows=batch_rows,
        seed=seed,
    )
    jobs = []
    left = limit
    rows_of = {s["path"]: s.get("rows") for s in manifest.get("shards", [])}
    for shard in shards:
        if left is not None and left <= 0:
            break
        jobs.append((str(shard), kind, dict(kw, max_rows=left)))
        if left is not None:
            n = rows_of.get(shard.name)
            left -= n if n is not None else pq.ParquetFile(shard).metadata.num_rows
    st = _State(max_t, reservoir, samples)
    for part in _states(jobs, workers):
        st.merge(part)
    warnings.extend(st.warnings)
    if st.cmp["errors"] > len(st.warnings):
        warnings.append(f"{st.cmp['errors']} meshes not compared in all")
    rows = st.totals["rows"]

    # rejects, streamed
    rej_reasons: Counter = Counter()
    rej_stages: dict[str, Counter] = {}
    rej_samples: dict[str, BottomK] = {}
    rej_rows = 0
    rej_path = root / REJECTS
    if rej_path.exists():
        rpf = pq.ParquetFile(rej_path)
        has_root = "root" in rpf.schema_arrow.names  # not in datasets made before it was
        columns = ["source", "stage", "reason", "detail"] + (["root"] if has_root else [])
        for batch in rpf.iter_batches(batch_size=4096, columns=columns):
            d = batch.to_pydict()
            input_roots = d["root"] if has_root else [None] * batch.num_rows
            for src, src_root, stage, reason, detail in zip(
                d["source"], input_roots, d["stage"], d["reason"], d["detail"]
            ):
                rej_rows += 1
                rej_reasons[reason] += 1
                rej_stages.setdefault(stage, Counter())[reason] += 1
                if reason not in rej_samples:
                    rej_samples[reason] = BottomK(reject_samples)
                rej_samples[reason].add(
                    sample_key(seed, "reject", rej_rows),
                    {"source": src, "root": src_root, "stage": stage, "detail": detail},
                )
    else:
        warnings.append(f"{rej_path}: missing; reject counts come from the manifest only")

    mc = manifest.get("counts", {})
    if limit is None and "kept" in mc and mc["kept"] != rows:
        warnings.append(f"manifest says {mc['kept']} kept rows, the shards hold {rows}")
    if rej_path.exists() and "rejected" in mc and mc["rejected"] != rej_rows:
        warnings.append(f"manifest says {mc['rejected']} rejected, {REJECTS} holds {rej_rows}")

    pm = np.asarray(st.per_mesh.values(), dtype=np.float64).reshape(-1, 3)
    exact = st.per_mesh.seen <= st.per_mesh.size
    pm_ratio = np.where(pm[:, 0] > 0, pm[:, 2] / (9 * np.maximum(pm[:, 0], 1)), 0.0)
    h = st.hists
    distributions = {
        "faces": summarize(h["faces"], pm[:, 0], exact),
        "vertices": summarize(h["vertices"], pm[:, 1], exact),
        "tokens": summarize(h["tokens"], pm[:, 2], exact),
        "ratio": summarize(h["ratio"], pm_ratio[pm[:, 0] > 0], exact),
    }

    compared, cmp_faces = st.cmp["compared"], st.cmp["faces"]
    table = []
    avd = {"t": list(range(1, max_t + 1)), "pairs": {}, "meshes": {}}
    if compare and compared:
        for name in COMPARISON:
            n_tok = st.cmp["tokens:" + name]
            table.append(
                {
                    "name": name,
                    "label": LABELS[name],
                    "tokens": int(n_tok),
                    "ratio": n_tok / (9 * cmp_faces),
                    "mean_ratio": st.cmp_ratio[name] / compared,
                    "paper": PAPER_RATIOS.get(name.removesuffix("_zyx")),
                }
            )
        for name in AVD_TOKENIZERS:
            avd["pairs"][name] = _nan_to_none(tk.avd_curve(st.avd_s[name], st.avd_c[name]))
            n = st.avd_mn[name]
            macro = st.avd_m[name] / np.where(n > 0, n, 1)
            macro[n == 0] = np.nan
            avd["meshes"][name] = _nan_to_none(macro)

    tot_faces = st.totals["faces"]
    return {
        "dataset": str(root),
        "kind": kind,
        "manifest": {
            "stage": manifest.get("stage"),
            "version": manifest.get("version", manifest.get("bptdata_version")),
            "inputs": manifest.get("inputs"),
        },
        "counts": {
            "discovered": mc.get("discovered"),
            "kept": mc.get("kept"),
            "rejected": mc.get("rejected"),
            "reasons": dict(mc.get("reasons", {})) or dict(sorted(rej_reasons.items())),
            "rows_read": rows,
            "rejects_read": rej_rows,
            "by_stage": {s: dict(sorted(c.items())) for s, c in sorted(rej_stages.items())},
        },
        "totals": {
            "faces": tot_faces,
            "vertices": st.totals["vertices"],
            "tokens": st.totals["tokens"],
        },
        "ratio": {
            "total": st.totals["tokens"] / (9 * tot_faces) if tot_faces else None,
            "per_mesh": distributions["ratio"],
        },
        "distributions": distributions,
        "token_limits": [
            {
                "label": label,
                "limit": lim,
                "meshes": int(st.within[label]),
                "share": st.within[label] / rows if rows else None,
            }
            for label, lim in TOKEN_LIMITS.items()
        ],
        "tokenizers": {
            "meshes": compared,
            "faces": cmp_faces,
            "errors": st.cmp["errors"],
            "rows": table,
        },
        "avd": avd,
        "scatter": {
            "faces": pm[:, 0].astype(np.int64).tolist(),
            "tokens": pm[:, 2].astype(np.int64).tolist(),
            "ratio": pm_ratio.tolist(),
        },
        "samples": {
            "kept": st.kept.values(),
            "rejected": {r: s.values() for r, s in sorted(rej_samples.items())},
        },
        "config": {
            "compare": compare,
            "max_t": max_t,
            "reservoir": reservoir,
            "samples": samples,
            "seed": seed,
            "limit": limit,
        },
        "warnings": warnings,
    }


def _nan_to_none(x: np.ndarray) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, dtype=np.float64)]
