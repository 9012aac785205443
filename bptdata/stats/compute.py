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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import tokenizers as tk
from ..dataset import load_manifest, rejects_path, shard_paths, verify_shard
from .groups import dataset_groups
from .shard import (
    AVD_TOKENIZERS,
    COMPARISON,
    LABELS,
    PAPER_RATIOS,
    RESERVOIR,
    TOKEN_LIMITS,
    ShardState,
    shard_states,
)
from .sketch import BottomK, sample_key, summarize


def _input_kind(manifest: dict, schema: pa.Schema | None) -> str:
    kind = manifest.get("kind")
    if kind in ("meshes", "train"):
        return kind
    if schema is not None:
        return "train" if "tokens" in schema.names else "meshes"
    return "meshes"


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
    if isinstance(rej, dict) and rej.get("sha256") and rejects_path(root, manifest).exists():
        verify_shard(rejects_path(root, manifest), rej["sha256"], manifest)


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
        A finished dataset folder (``manifest.json``, shards, rejects table; bptdata 0.1's too).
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
        (faces, vertices, tokens, ratio), ``groups`` (near-duplicate groups and the split's
        sizes, :func:`~bptdata.stats.groups.dataset_groups`; None without a group column),
        ``token_limits``, ``tokenizers`` (the comparison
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
    kind = _input_kind(manifest, pq.read_schema(shards[0]) if shards else None)
    kw = {"compare": compare, "max_t": max_t, "reservoir": reservoir, "samples": samples}
    kw.update(batch_rows=batch_rows, seed=seed)
    st = ShardState(max_t, reservoir, samples)
    jobs = _jobs(shards, manifest, kind, kw, limit)
    for part in shard_states(jobs, workers):
        st.merge(part)
    rej = _read_rejects(rejects_path(root, manifest), seed, reject_samples)
    rows, mc = st.totals["rows"], manifest.get("counts", {})
    warnings = [*st.warnings, *_warnings(st, rej, mc, limit, rows)]
    distributions, pm, pm_ratio = _distributions(st)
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
            "reasons": dict(mc.get("reasons", {})) or dict(sorted(rej.reasons.items())),
            "rows_read": rows,
            "rejects_read": rej.rows,
            "by_stage": {s: dict(sorted(c.items())) for s, c in sorted(rej.stages.items())},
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
        "quality": _quality(st, manifest),
        "groups": dataset_groups([Path(j[0]) for j in jobs], rejects_path(root, manifest)),
        "token_limits": [
            {
                "label": label,
                "limit": lim,
                "meshes": int(st.within[label]),
                "share": st.within[label] / rows if rows else None,
            }
            for label, lim in TOKEN_LIMITS.items()
        ],
        **_comparison(st, compare, max_t),
        "scatter": {
            "faces": pm[:, 0].astype(np.int64).tolist(),
            "tokens": pm[:, 2].astype(np.int64).tolist(),
            "ratio": pm_ratio.tolist(),
        },
        "samples": {
            "kept": st.kept.values(),
            "rejected": {r: s.values() for r, s in sorted(rej.samples.items())},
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


def _jobs(shards: list[Path], manifest: dict, kind: str, kw: dict, limit: int | None) -> list:
    """One ``(shard, kind, options)`` job per shard read; ``limit`` rows at most in all."""
    jobs = []
    left = limit
    rows_of = {Path(s["path"]).name: s.get("rows") for s in manifest.get("shards", [])}
    for shard in shards:
        if left is not None and left <= 0:
            break
        jobs.append((str(shard), kind, dict(kw, max_rows=left)))
        if left is not None:
            n = rows_of.get(shard.name)
            left -= n if n is not None else pq.ParquetFile(shard).metadata.num_rows
    return jobs


@dataclass
class RejectCounts:
    """What the rejects table holds: rows, per reason, per stage, and a sample per reason."""

    path: Path
    present: bool = False
    rows: int = 0
    reasons: Counter = field(default_factory=Counter)
    stages: dict[str, Counter] = field(default_factory=dict)
    samples: dict[str, BottomK] = field(default_factory=dict)


def _read_rejects(path: Path, seed: int, per_reason: int) -> RejectCounts:
    """Stream the rejects table (absent: empty counts, ``present`` False)."""
    rej = RejectCounts(path, present=path.exists())
    if not rej.present:
        return rej
    rpf = pq.ParquetFile(path)
    has_root = "root" in rpf.schema_arrow.names  # not in datasets made before it was
    columns = ["source", "stage", "reason", "detail"] + (["root"] if has_root else [])
    for batch in rpf.iter_batches(batch_size=4096, columns=columns):
        d = batch.to_pydict()
        input_roots = d["root"] if has_root else [None] * batch.num_rows
        for src, src_root, stage, reason, detail in zip(
            d["source"], input_roots, d["stage"], d["reason"], d["detail"]
        ):
            rej.rows += 1
            rej.reasons[reason] += 1
            rej.stages.setdefault(stage, Counter())[reason] += 1
            sample = rej.samples.setdefault(reason, BottomK(per_reason))
            sample.add(
                sample_key(seed, "reject", rej.rows),
                {"source": src, "root": src_root, "stage": stage, "detail": detail},
            )
    return rej


def _warnings(st: ShardState, rej: RejectCounts, mc: dict, limit, rows: int) -> list[str]:
    """Where the comparison, the rejects table or the manifest's counts fall short."""
    out = []
    if st.cmp["errors"] > len(st.warnings):
        out.append(f"{st.cmp['errors']} meshes not compared in all")
    if not rej.present:
        out.append(f"{rej.path}: missing; reject counts come from the manifest only")
    if limit is None and "kept" in mc and mc["kept"] != rows:
        out.append(f"manifest says {mc['kept']} kept rows, the shards hold {rows}")
    if rej.present and "rejected" in mc and mc["rejected"] != rej.rows:
        out.append(f"manifest says {mc['rejected']} rejected, {rej.path.name} holds {rej.rows}")
    return out


def _distributions(st: ShardState) -> tuple[dict, np.ndarray, np.ndarray]:
    """Faces, vertices, tokens and ratio summaries; the per-mesh sample (M, 3) and its ratios."""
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
    return distributions, pm, pm_ratio


def _quality(st: ShardState, manifest: dict) -> dict:
    """The quality score of kept rows (bptdata.quality_model), where stored."""
    h = st.hists["quality"]
    seen_all = st.quality.seen <= st.quality.size
    return {
        "distribution": summarize(h, np.array(st.quality.values()), seen_all) if h.n else None,
        "threshold": (manifest.get("config") or {}).get("filters", {}).get("min_quality"),
        "lowest_kept": st.lowest.values(),
    }


def _comparison(st: ShardState, compare: bool, max_t: int) -> dict:
    """The tokenizer comparison table and the AVD curves (empty without ``compare``)."""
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
    tokenizers = {"meshes": compared, "faces": cmp_faces, "errors": st.cmp["errors"], "rows": table}
    return {"tokenizers": tokenizers, "avd": avd}


def _nan_to_none(x: np.ndarray) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, dtype=np.float64)]
