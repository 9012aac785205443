"""Dataset statistics: outcomes, size distributions, compression ratios, tokenizer comparison, AVD.

:func:`compute_stats` streams a meshes dataset (``bptdata ingest``) or a training dataset
(``bptdata tokenize``) batch by batch. Everything it keeps is either additive (counters, fixed-bin
histograms, per-lag distance sums) or bounded (seeded reservoirs of per-mesh values and of sample
rows for thumbnails), so its memory does not grow with the dataset. The result is a plain
JSON-serializable dict; :func:`render_terminal` prints it as tables and :mod:`bptdata.report`
turns it into an HTML page.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import tokenizers as tk
from .codec import encode
from .dataset import REJECTS, DatasetError, load_manifest, shard_paths
from .schema import column_to_arrays

#: token budgets whose share of meshes is reported: the paper's 4k/8k windows, its 9600 context,
#: and 16k
TOKEN_LIMITS = {"4k": 4096, "8k": 8192, "9600": 9600, "16k": 16384}
#: per-mesh values kept for quantiles and the ratio-vs-faces plot (exact below this many meshes)
RESERVOIR = 20_000
#: the tokenizer rows of the comparison table: the four of :data:`bptdata.tokenizers.TOKENIZERS`
#: on the reference order, plus vanilla and AMT on their own z-y-x order (see README)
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
_QUANTILES = (0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99)


class _Hist:
    """A histogram with fixed edges plus exact count, sum, min and max (merge by addition)."""

    def __init__(self, edges: np.ndarray):
        self.edges = np.asarray(edges, dtype=np.float64)
        self.counts = np.zeros(len(self.edges) - 1, dtype=np.int64)
        self.n = 0
        self.total = 0.0
        self.lo = np.inf
        self.hi = -np.inf

    def add(self, values) -> None:
        x = np.asarray(values, dtype=np.float64)
        if not len(x):
            return
        clipped = np.clip(x, self.edges[0], self.edges[-1])
        self.counts += np.histogram(clipped, self.edges)[0]
        self.n += len(x)
        self.total += float(x.sum())
        self.lo = min(self.lo, float(x.min()))
        self.hi = max(self.hi, float(x.max()))


class _Reservoir:
    """Algorithm R: a uniform sample of at most ``size`` items of a stream, seeded."""

    def __init__(self, size: int, rng: np.random.Generator):
        self.size = size
        self.rng = rng
        self.items: list = []
        self.seen = 0

    def add(self, item) -> None:
        self.seen += 1
        if len(self.items) < self.size:
            self.items.append(item)
            return
        j = int(self.rng.integers(0, self.seen))
        if j < self.size:
            self.items[j] = item


def _summary(hist: _Hist, sample: np.ndarray, exact: bool) -> dict:
    out = {
        "count": hist.n,
        "min": hist.lo if hist.n else None,
        "max": hist.hi if hist.n else None,
        "mean": hist.total / hist.n if hist.n else None,
        "quantiles": {
            f"p{round(q * 100)}": float(np.quantile(sample, q)) if len(sample) else None
            for q in _QUANTILES
        },
        "quantiles_exact": exact,
        "hist": {"edges": hist.edges.tolist(), "counts": hist.counts.tolist()},
    }
    return out


def _list_column(col: pa.Array) -> list[np.ndarray]:
    offsets = col.offsets.to_numpy()
    flat = col.values.to_numpy(zero_copy_only=False)
    return [flat[offsets[i] : offsets[i + 1]] for i in range(len(col))]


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
) -> dict:
    """Statistics of a meshes or training dataset, streaming its shards.

    Parameters
    ----------
    dataset_dir : path-like
        A finished dataset folder (``manifest.json``, shards, ``rejects.parquet``).
    compare : bool
        Also run the comparison tokenizers (:data:`COMPARISON`) and AVD@t on every kept mesh
        (the slow part: AMT and, for a meshes dataset, BPT are per-face Python loops).
    max_t : int
        AVD@t is computed for t = 1..max_t.
    reservoir : int
        Per-mesh values kept for quantiles and scatter plots (exact up to this many meshes).
    samples, reject_samples : int
        Kept rows, and rejects per reason, sampled (seeded, uniform) for thumbnails.
    batch_rows : int
        Rows per Arrow batch read; memory is bounded by this many meshes plus the reservoirs.
    seed : int
        Seed of the reservoirs.
    limit : int, optional
        Read only the first ``limit`` kept rows (a quick look at a huge dataset).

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
        When the folder is not a finished dataset or a shard lacks the columns needed.
    """
    root = Path(dataset_dir)
    manifest = load_manifest(root)
    shards = shard_paths(root)
    rng = np.random.default_rng(seed)
    warnings: list[str] = []

    schema = pq.read_schema(shards[0]) if shards else None
    kind = _input_kind(manifest, schema)
    cols = ["uid", "source", "vertices", "faces"]
    if kind == "train":
        cols += ["tokens"]
    if schema is not None:
        missing = [c for c in cols if c not in schema.names]
        if missing:
            raise DatasetError(f"{shards[0]}: no column(s) {missing} for a {kind} dataset")

    hists = {
        "faces": _Hist(_SIZE_EDGES),
        "vertices": _Hist(_SIZE_EDGES),
        "tokens": _Hist(_SIZE_EDGES),
        "ratio": _Hist(_RATIO_EDGES),
    }
    per_mesh = _Reservoir(reservoir, rng)  # (faces, vertices, tokens) per mesh
    kept_sample = _Reservoir(samples, rng)
    within = Counter()
    tot_faces = tot_vertices = tot_tokens = 0
    cmp_tokens = Counter()
    cmp_ratio_sum = Counter()
    avd_s = {n: np.zeros(max_t) for n in AVD_TOKENIZERS}
    avd_c = {n: np.zeros(max_t, dtype=np.int64) for n in AVD_TOKENIZERS}
    avd_macro = {n: np.zeros(max_t) for n in AVD_TOKENIZERS}
    avd_macro_n = {n: np.zeros(max_t, dtype=np.int64) for n in AVD_TOKENIZERS}
    rows = 0
    compared = 0
    cmp_errors = 0
    cmp_faces = 0

    done = False
    for shard in shards:
        if done:
            break
        pf = pq.ParquetFile(shard)
        row_in_shard = 0
        for batch in pf.iter_batches(batch_size=batch_rows, columns=cols):
            verts = column_to_arrays(batch.column("vertices"), np.int16)
            faces = column_to_arrays(batch.column("faces"), np.int32)
            toks = _list_column(batch.column("tokens")) if kind == "train" else None
            uids = batch.column("uid").to_pylist()
            sources = batch.column("source").to_pylist()
            for i in range(batch.num_rows):
                if limit is not None and rows >= limit:
                    done = True
                    break
                v, f = verts[i], faces[i]
                t = toks[i] if toks is not None else encode(v, f)
                nf, nv, nt = len(f), len(v), len(t)
                tot_faces += nf
                tot_vertices += nv
                tot_tokens += nt
                ratio = nt / (9 * nf) if nf else 0.0
                hists["faces"].add([nf])
                hists["vertices"].add([nv])
                hists["tokens"].add([nt])
                if nf:
                    hists["ratio"].add([ratio])
                for label, lim in TOKEN_LIMITS.items():
                    within[label] += nt <= lim
                per_mesh.add((nf, nv, nt))
                kept_sample.add(
                    {
                        "uid": uids[i],
                        "source": sources[i],
                        "shard": shard.name,
                        "row": row_in_shard + i,
                        "num_faces": nf,
                        "num_tokens": nt,
                    }
                )
                if compare and nf:
                    try:
                        res = compare_mesh(v, f, tokens=t, max_t=max_t)
                    except ValueError as exc:  # tokens that do not match the mesh
                        cmp_errors += 1
                        if cmp_errors <= 5:
                            warnings.append(f"{shard.name} {uids[i]}: not compared: {exc}")
                        res = None
                if compare and nf and res is not None:
                    compared += 1
                    cmp_faces += nf
                    for name, (n_tok, s, c) in res.items():
                        cmp_tokens[name] += n_tok
                        cmp_ratio_sum[name] += n_tok / (9 * nf)
                        if s is not None:
                            avd_s[name] += s
                            avd_c[name] += c
                            curve = tk.avd_curve(s, c)
                            ok = ~np.isnan(curve)
                            avd_macro[name][ok] += curve[ok]
                            avd_macro_n[name] += ok
                rows += 1
            row_in_shard += batch.num_rows
            if done:
                break

    # rejects, streamed
    rej_reasons: Counter = Counter()
    rej_stages: dict[str, Counter] = {}
    rej_samples: dict[str, _Reservoir] = {}
    rej_rows = 0
    rej_path = root / REJECTS
    if rej_path.exists():
        rpf = pq.ParquetFile(rej_path)
        for batch in rpf.iter_batches(
            batch_size=4096, columns=["source", "stage", "reason", "detail"]
        ):
            d = batch.to_pydict()
            for src, stage, reason, detail in zip(
                d["source"], d["stage"], d["reason"], d["detail"]
            ):
                rej_rows += 1
                rej_reasons[reason] += 1
                rej_stages.setdefault(stage, Counter())[reason] += 1
                if reason not in rej_samples:
                    rej_samples[reason] = _Reservoir(reject_samples, rng)
                rej_samples[reason].add({"source": src, "stage": stage, "detail": detail})
    else:
        warnings.append(f"{rej_path}: missing; reject counts come from the manifest only")

    mc = manifest.get("counts", {})
    if limit is None and "kept" in mc and mc["kept"] != rows:
        warnings.append(f"manifest says {mc['kept']} kept rows, the shards hold {rows}")
    if rej_path.exists() and "rejected" in mc and mc["rejected"] != rej_rows:
        warnings.append(f"manifest says {mc['rejected']} rejected, {REJECTS} holds {rej_rows}")

    pm = np.asarray(per_mesh.items, dtype=np.float64).reshape(-1, 3)
    exact = per_mesh.seen <= per_mesh.size
    pm_ratio = np.where(pm[:, 0] > 0, pm[:, 2] / (9 * np.maximum(pm[:, 0], 1)), 0.0)
    distributions = {
        "faces": _summary(hists["faces"], pm[:, 0], exact),
        "vertices": _summary(hists["vertices"], pm[:, 1], exact),
        "tokens": _summary(hists["tokens"], pm[:, 2], exact),
        "ratio": _summary(hists["ratio"], pm_ratio[pm[:, 0] > 0], exact),
    }

    table = []
    if compare and compared:
        for name in COMPARISON:
            table.append(
                {
                    "name": name,
                    "label": LABELS[name],
                    "tokens": int(cmp_tokens[name]),
                    "ratio": cmp_tokens[name] / (9 * cmp_faces),
                    "mean_ratio": cmp_ratio_sum[name] / compared,
                    "paper": PAPER_RATIOS.get(name.removesuffix("_zyx")),
                }
            )
    avd = {"t": list(range(1, max_t + 1)), "pairs": {}, "meshes": {}}
    if compare and compared:
        for name in AVD_TOKENIZERS:
            avd["pairs"][name] = _nan_to_none(tk.avd_curve(avd_s[name], avd_c[name]))
            with np.errstate(invalid="ignore", divide="ignore"):
                macro = avd_macro[name] / np.where(avd_macro_n[name] > 0, avd_macro_n[name], 1)
            macro[avd_macro_n[name] == 0] = np.nan
            avd["meshes"][name] = _nan_to_none(macro)

    return {
        "dataset": str(root),
        "kind": kind,
        "manifest": {
            "stage": manifest.get("stage"),
            "version": manifest.get("version"),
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
        "totals": {"faces": tot_faces, "vertices": tot_vertices, "tokens": tot_tokens},
        "ratio": {
            "total": tot_tokens / (9 * tot_faces) if tot_faces else None,
            "per_mesh": distributions["ratio"],
        },
        "distributions": distributions,
        "token_limits": [
            {
                "label": label,
                "limit": lim,
                "meshes": int(within[label]),
                "share": within[label] / rows if rows else None,
            }
            for label, lim in TOKEN_LIMITS.items()
        ],
        "tokenizers": {"meshes": compared, "faces": cmp_faces, "errors": cmp_errors, "rows": table},
        "avd": avd,
        "scatter": {
            "faces": pm[:, 0].astype(np.int64).tolist(),
            "tokens": pm[:, 2].astype(np.int64).tolist(),
            "ratio": pm_ratio.tolist(),
        },
        "samples": {
            "kept": kept_sample.items,
            "rejected": {r: s.items for r, s in sorted(rej_samples.items())},
        },
        "config": {
            "compare": compare,
            "max_t": max_t,
            "reservoir": reservoir,
            "seed": seed,
            "limit": limit,
        },
        "warnings": warnings,
    }


def _nan_to_none(x: np.ndarray) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, dtype=np.float64)]


# ---------------------------------------------------------------------------- terminal


def _fmt(x, digits: int = 0) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and digits:
        return f"{x:.{digits}f}"
    return f"{int(round(x)):,}"


AVD_SHOWN = (1, 2, 4, 8, 16, 32, 64)


def render_terminal(stats: dict) -> str:
    """The statistics of :func:`compute_stats` as plain-text tables."""
    lines = []
    c = stats["counts"]
    lines.append(f"dataset  {stats['dataset']}  ({stats['kind']})")
    lines.append("")
    lines.append("outcomes")
    lines.append(f"  {'discovered':<38}{_fmt(c['discovered']):>10}")
    lines.append(f"  {'kept':<38}{_fmt(c['kept']):>10}")
    lines.append(f"  {'rejected':<38}{_fmt(c['rejected']):>10}")
    if c["by_stage"]:
        lines.append("  rejects by stage / reason")
        for stage, reasons in c["by_stage"].items():
            for reason, n in reasons.items():
                lines.append(f"    {stage + ' / ' + reason:<36}{_fmt(n):>10}")
    elif c["reasons"]:
        for reason, n in c["reasons"].items():
            lines.append(f"    {reason:<36}{_fmt(n):>10}")
    lines.append("")
    lines.append(f"distributions over {_fmt(c['rows_read'])} kept meshes")
    d = stats["distributions"]
    head = f"  {'':<10}{'min':>9}{'p10':>9}{'p50':>9}{'mean':>10}{'p90':>9}{'p99':>9}{'max':>9}"
    lines.append(head)
    for name in ("faces", "vertices", "tokens", "ratio"):
        s = d[name]
        q = s["quantiles"]
        digits = 3 if name == "ratio" else 0
        row = [s["min"], q["p10"], q["p50"], s["mean"], q["p90"], q["p99"], s["max"]]
        cells = [_fmt(float(x) if x is not None else None, digits) for x in row]
        lines.append(
            f"  {name:<10}{cells[0]:>9}{cells[1]:>9}{cells[2]:>9}{cells[3]:>10}"
            f"{cells[4]:>9}{cells[5]:>9}{cells[6]:>9}"
        )
    if not d["faces"]["quantiles_exact"]:
        lines.append(f"  (quantiles from a uniform sample of {stats['config']['reservoir']:,})")
    lines.append("")
    t = stats["totals"]
    r = stats["ratio"]["total"]
    lines.append(
        f"compression ratio  {_fmt(r, 4)}  = {t['tokens']:,} tokens / (9 x {t['faces']:,} faces)"
    )
    lines.append("")
    lines.append("meshes within a token budget (BPT tokens, no BOS/EOS)")
    for row in stats["token_limits"]:
        share = "-" if row["share"] is None else f"{100 * row['share']:.1f}%"
        lines.append(f"  <= {row['limit']:<8}{_fmt(row['meshes']):>10}{share:>9}")
    tz = stats["tokenizers"]
    if tz["rows"]:
        lines.append("")
        lines.append(
            f"tokenizer comparison on {tz['meshes']:,} meshes, {tz['faces']:,} faces"
            " (ratio = tokens / 9 x faces)"
        )
        lines.append(f"  {'tokenizer':<28}{'tokens':>12}{'ratio':>9}{'mean/mesh':>11}{'paper':>8}")
        for row in tz["rows"]:
            paper = "" if row["paper"] is None else f"{row['paper']:.2f}"
            lines.append(
                f"  {row['label']:<28}{row['tokens']:>12,}{row['ratio']:>9.4f}"
                f"{row['mean_ratio']:>11.4f}{paper:>8}"
            )
        avd = stats["avd"]["pairs"]
        if avd:
            lines.append("")
            lines.append(
                "AVD@t (mean distance to each of the t previous vertices, quantized units)"
            )
            ts = [x for x in AVD_SHOWN if x <= len(stats["avd"]["t"])]
            lines.append(f"  {'order':<28}" + "".join(f"{'@' + str(x):>8}" for x in ts))
            for name, curve in avd.items():
                vals = "".join(
                    f"{'-' if curve[x - 1] is None else format(curve[x - 1], '.2f'):>8}" for x in ts
                )
                lines.append(f"  {LABELS[name]:<28}{vals}")
    for w in stats["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines) + "\n"


def to_json(stats: dict) -> str:
    """``stats`` as indented JSON (what ``bptdata stats --json`` prints)."""
    return json.dumps(stats, indent=2, sort_keys=False)
