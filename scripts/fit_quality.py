"""Fit the quality model (bptdata/quality_model.json) on data made from ../shared/corpus.

The data: every artist file as it is (label 1); every scan and dense file, and isotropic remeshes
of a seeded sample of artist files, each decimated with fast-simplification (quadric error) to
many face counts from 300 to 10,000 (label 0). Each mesh goes through bptdata's own
preprocessing (7-bit quantization, as ingest does) and is measured with bptdata.metrics and
bptdata.quality. Sources for leave-one-source-out validation: an artist kit folder; a scan with
all its decimations (the corpus's own decimated scans count as their scan's members); an artist
file's remeshes, with the marching-cubes remesh of the same file in the corpus.

Prints per-source and per-face-count tables of the held-out predictions, then fits on all of it
and writes the coefficients. Deterministic (seeded; one process).

With ``--decisions DATASET/review.jsonl`` (``bptdata review``'s decisions) the curator's meshes
join the data: each decided file is found through the dataset (by its sha256), measured the same
way, labelled 1 (keep) or 0 (reject), grouped by its folder, and given ``--decision-share`` of
the total weight. The script then prints the held-out tables again with them, and the decided
meshes' side of the threshold under the shipped model and held out after; ``--out FILE`` writes
the refitted model where a pipeline TOML names it (``[filters] quality_model = "FILE"``).

Usage: python scripts/fit_quality.py [--corpus ../shared/corpus] [--cache FILE] [--write]
       python scripts/fit_quality.py --cache FILE --decisions DATASET/review.jsonl --out model.json
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bptdata.ingest.config import FilterConfig, MetricsConfig  # noqa: E402
from bptdata.ingest.filters import apply_filters  # noqa: E402
from bptdata.io.load import load_mesh  # noqa: E402
from bptdata.metrics import measure  # noqa: E402
from bptdata.quality_model import (  # noqa: E402
    FEATURES,
    MODEL_PATH,
    design,
    explain,
    features,
    score_features,
)
from bptdata.quantize import preprocess  # noqa: E402

#: face counts the scans and remeshes are decimated to
TARGETS = [300, 450, 600, 800, 1000, 1300, 1600, 2000, 2500, 3000, 4000, 5000, 6500, 8000, 10000]
#: artist files remeshed (isotropic, pymeshlab) and then decimated
REMESH_COUNT = 24
SEED = 18
#: the corpus's own decimated scans and the source they belong to
SCAN_SOURCE = {
    "scan/stanford-bunny-dec95.obj": "bunny",
    "scan/stanford-bunny.obj": "bunny",
    "scan/bunny.off": "bunny",
    "scan/fertility-dec70.obj": "fertility",
    "scan/fertility.off": "fertility",
    "scan/camel.obj": "camel",
    "scan/camelhead.off": "camel",
}
#: the L2 penalty on the weights, and Newton's steps at most
L2, NEWTON_STEPS = 10.0, 50
#: the share of a poor source's weight on its corpus files as they are (the rest on what the
#: script made of them): real meshes, not variants
CORPUS_SHARE = 0.3
#: the artist rows' share of the total weight
ARTIST_WEIGHT = 0.5


def artist_source(path: str) -> str:
    """A Kenney kit folder, or a Quaternius pack (its files' name prefix: one pack, one author's
    session; the folder gathers 26 of them)."""
    kit = path.split("/")[1]
    if kit != "quaternius":
        return "kit:" + kit
    name = Path(path).name
    m = re.match(r"(.*?pack(_[0-9])?)_", name) or re.match(r"([a-z]+_[a-z0-9]+)_", name)
    return "kit:quaternius/" + m.group(1)


def quantized_row(vertices, faces) -> dict | None:
    """The metrics ingest would store for this mesh (its preprocessing, its measures)."""
    q = preprocess(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), 7, True)
    if len(q.faces) < 4:
        return None
    dup = len(faces) - q.collapsed - len(q.faces)
    c = MetricsConfig()  # the default preset's
    m = measure(
        q.vertices,
        q.faces,
        vertices,
        len(faces),
        q.collapsed,
        dup,
        c.decimate_fraction,
        c.decimate_min_faces,
        False,
        c.decimate_max_edge_cv,
        score=False,
    )
    m["num_faces"], m["num_vertices"] = len(q.faces), len(q.vertices)
    return m


def decimations(vertices, faces):
    """(target, vertices, faces) for every target below the mesh's own face count."""
    import fast_simplification

    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int32)
    for t in TARGETS:
        if t < 0.9 * len(f):
            dv, df = fast_simplification.simplify(v, f, target_reduction=1.0 - t / len(f))
            yield t, dv, df


def symmetrized(vertices, faces):
    """The half left of the bounding box's mid-plane x = m and its mirror image, welded on the
    plane: what a sculpt made with symmetry on (or a symmetrized scan) looks like."""
    v = np.asarray(vertices, np.float64).copy()
    f = np.asarray(faces, np.int64)
    m = (v[:, 0].min() + v[:, 0].max()) / 2
    f = f[v[f, 0].mean(axis=1) <= m]
    v[:, 0] = np.minimum(v[:, 0], m)  # the faces crossing the plane end on it
    w = v.copy()
    w[:, 0] = 2 * m - w[:, 0]
    both = np.concatenate([v, w])
    uniq, inv = np.unique(both, axis=0, return_inverse=True)  # the plane's vertices weld
    inv = inv.reshape(-1)
    g = np.concatenate([inv[f], inv[f[:, ::-1] + len(v)]])
    g = g[(g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])]
    return uniq, g


def remesh(vertices, faces):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int32)))
    ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PercentageValue(1.5))
    m = ms.current_mesh()
    return m.vertex_matrix(), m.face_matrix()


def build(corpus: Path) -> list[dict]:
    """Every sample: its metrics plus ``label``, ``group``, ``kind``, ``target``, ``name``."""
    with open(corpus / "labels.csv") as fh:
        labels = {r["path"]: r["kind"] for r in csv.DictReader(fh)}
    rows = []

    def add(m, label, group, kind, target, name):
        if m is not None:
            rows.append(
                {**m, "label": label, "group": group, "kind": kind, "target": target, "name": name}
            )

    artist = sorted(p for p, k in labels.items() if k == "artist")
    for p in artist:
        raw = load_mesh(corpus / p)
        add(quantized_row(raw.vertices, raw.faces), 1, artist_source(p), "artist", 0, p)
    rng = np.random.default_rng(SEED)
    for p in sorted(rng.choice(artist, REMESH_COUNT, replace=False)):
        raw = load_mesh(corpus / p)
        stem = Path(p).stem
        rv, rf = remesh(raw.vertices, raw.faces)
        add(quantized_row(rv, rf), 0, "shape:" + stem, "remesh", -1, p)
        for t, dv, df in decimations(rv, rf):
            add(quantized_row(dv, df), 0, "shape:" + stem, "remesh", t, p)
    for p in sorted(p for p, k in labels.items() if k in ("scan", "dense")):
        raw = load_mesh(corpus / p)
        stem = Path(p).stem
        if p.startswith("dense/mc-"):
            group, kind = "shape:" + stem.removeprefix("mc-").removesuffix("-r96"), "mc"
        else:
            group, kind = "scan:" + SCAN_SOURCE.get(p, stem), labels[p]
        add(quantized_row(raw.vertices, raw.faces), 0, group, kind, -1, p)
        for t, dv, df in decimations(raw.vertices, raw.faces):
            add(quantized_row(dv, df), 0, group, kind, t, p)
            if kind != "mc":  # sculpts and symmetrized scans: the mirror measure alone is no proof
                add(quantized_row(*symmetrized(dv, df)), 0, group, "mirrored", t, p)
        print(f"  {p}: {len(raw.faces)} faces", file=sys.stderr)
    return rows


def matrix(rows: list[dict]) -> np.ndarray:
    return np.array([features(r) for r in rows], dtype=np.float64)


def fit(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> dict:
    """Logistic regression on the standardized inputs and their pairwise products, rows weighted
    by ``w``, an L2 penalty of L2 on the weights (Newton's method; the loss is convex)."""
    fill = np.nanmedian(x, axis=0)
    x = np.where(np.isnan(x), fill, x)
    mean, std = x.mean(axis=0), x.std(axis=0)
    std = np.where(std > 0, std, 1.0)  # a constant input: its z is 0 and its weights too
    z = np.clip((x - mean) / std, -6.0, 6.0)
    phi = np.concatenate([design(z), np.ones((len(z), 1))], axis=1)
    pen = np.r_[np.full(phi.shape[1] - 1, L2), 0.0]  # the intercept is not penalized
    b = np.zeros(phi.shape[1])
    for _ in range(NEWTON_STEPS):
        p = 1.0 / (1.0 + np.exp(-np.clip(phi @ b, -60.0, 60.0)))
        grad = phi.T @ ((p - y) * w) + pen * b
        hess = (phi * (p * (1 - p) * w)[:, None]).T @ phi + np.diag(pen)
        step = np.linalg.solve(hess, grad)
        b -= step
        if np.abs(step).max() < 1e-9:
            break
    k = x.shape[1]
    return {
        "features": FEATURES,
        "fill": fill.tolist(),
        "mean": mean.tolist(),
        "std": std.tolist(),
        "w1": b[:k].tolist(),
        "w2": b[k:-1].tolist(),
        "bias": float(b[-1]),
    }


def weights(rows) -> np.ndarray:
    """Artist rows share ARTIST_WEIGHT of the total, the poor sources the rest equally (a
    scan's decimations weigh what a corpus file with none does); within a poor source its
    corpus files as they are take CORPUS_SHARE."""
    y = np.array([r["label"] for r in rows])
    groups = np.array([r["group"] for r in rows])
    orig = np.array([r["target"] == -1 and r["kind"] != "remesh" for r in rows])
    w = np.zeros(len(rows))
    w[y == 1] = ARTIST_WEIGHT / max((y == 1).sum(), 1)
    poor = sorted(set(groups[y == 0]))
    for g in poor:
        m = (groups == g) & (y == 0)
        share = CORPUS_SHARE if (m & orig).any() and (m & ~orig).any() else None
        if share is None:
            w[m] = (1 - ARTIST_WEIGHT) / len(poor) / m.sum()
        else:
            w[m & orig] = share * (1 - ARTIST_WEIGHT) / len(poor) / (m & orig).sum()
            w[m & ~orig] = (1 - share) * (1 - ARTIST_WEIGHT) / len(poor) / (m & ~orig).sum()
    return w * len(rows)


def loso(rows, x, y, weigh=weights):
    """Held-out scores: each source's rows scored by a model fitted without that source."""
    groups = np.array([r["group"] for r in rows])
    out = np.zeros(len(rows))
    models = {}
    for g in sorted(set(groups)):
        held = groups == g
        train = [r for r, h in zip(rows, held) if not h]
        models[g] = fit(x[~held], y[~held], weigh(train))
        out[held] = score_features(x[held], models[g])
    return out, models


def decided_rows(decisions: Path, dataset: Path) -> list[dict]:
    """The files a curator decided on, measured as the corpus files are: label 1 keep, 0 reject;
    group ``review:<folder>`` (a folder's files are held out together)."""
    import hashlib

    from bptdata.review import ReviewIndex, read_decisions

    index = ReviewIndex(dataset)
    by_sha = {sha: i for i, sha in enumerate(index.sha256) if sha}
    rows = []
    for sha, (decision, _) in sorted(read_decisions(decisions).items()):
        i = by_sha.get(sha)
        where = index.input_path(i) if i is not None else None
        if where is None:
            print(f"  {sha[:12]}: not in {dataset}; left out", file=sys.stderr)
            continue
        path = Path(where[0])
        if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != sha:
            print(f"  {path}: gone or changed since it was decided; left out", file=sys.stderr)
            continue
        raw = load_mesh(path)
        m = quantized_row(raw.vertices, raw.faces)
        folder = str(Path(index.source[i]).parent)
        label = 1 if decision == "keep" else 0
        if m is not None:
            rows.append({**m, "label": label, "group": f"review:{folder}", "kind": "review",
                         "target": -1, "name": index.source[i]})  # fmt: skip
    return rows


def weights_with_decisions(share: float):
    """:func:`weights` for the corpus rows, scaled to 1 - ``share``; the decided rows split
    ``share`` of the total weight equally."""

    def weigh(rows) -> np.ndarray:
        mine = np.array([r["kind"] == "review" for r in rows])
        w = np.zeros(len(rows))
        if (~mine).any():
            w[~mine] = weights([r for r, m in zip(rows, mine) if not m]) / (~mine).sum()
            w[~mine] *= 1 - share if mine.any() else 1.0
        if mine.any():
            w[mine] = share / mine.sum()
        return w * len(rows)

    return weigh


def decided_table(rows, shipped, held_out, threshold) -> None:
    """Per folder of decided meshes: the share on the curator's side of the threshold."""
    by = defaultdict(list)
    for i, r in enumerate(rows):
        by[(r["label"], r["group"])].append(i)
    print(f"\ndecided meshes: share on the curator's side of {threshold} (keep: >=, reject: <)")
    print(f"{'folder':44s} {'n':>4s} {'shipped':>8s} {'held out':>9s}")
    right = lambda s, ix, lab: (s[ix] >= threshold) if lab else (s[ix] < threshold)  # noqa: E731
    for (lab, g), ix in sorted(by.items()):
        name = ("keep   " if lab else "reject ") + g
        print(f"{name[:44]:44s} {len(ix):4d} {_share(right(shipped, ix, lab)):>8s} "
              f"{_share(right(held_out, ix, lab)):>9s}")  # fmt: skip
    ix = list(range(len(rows)))
    lab = np.array([r["label"] for r in rows]) == 1
    both = lambda s: np.where(lab, s >= threshold, s < threshold)  # noqa: E731
    print(
        f"{'all decided':44s} {len(ix):4d} {_share(both(shipped)):>8s} {_share(both(held_out)):>9s}"
    )


def _share(ks) -> str:
    return f"{100 * np.mean(ks):5.1f}%"


def tables(rows, s, threshold, models) -> None:
    """Held-out outcomes per source, per face count and per kind; the artist files lost.

    ``quality`` is the decimated_scan rule alone (meshes under quality_min_faces never fire);
    ``all rules`` the default preset's whole filter chain (a reject by any rule).
    """
    cfg = FilterConfig()
    small = np.array([r["num_faces"] < cfg.quality_min_faces for r in rows])
    kept = (s >= threshold) | small
    others = FilterConfig(rules=tuple(n for n in cfg.rules if n != "decimated_scan"))
    chain = kept & np.array([apply_filters(r, others) is None for r in rows])
    label = np.array([r["label"] for r in rows])
    by = defaultdict(list)
    for i, r in enumerate(rows):
        by[(r["label"], r["group"])].append(i)
    print(f"\nheld out (leave one source out), threshold {threshold}: share kept")
    print(f"{'source':44s} {'n':>4s} {'quality':>8s} {'all rules':>9s}")
    for (lab, g), ix in sorted(by.items(), key=lambda t: (-t[0][0], t[0][1])):
        name = ("artist " if lab else "poor   ") + g
        print(f"{name[:44]:44s} {len(ix):4d} {_share(kept[ix]):>8s} {_share(chain[ix]):>9s}")
    for lab, what in ((1, "artist files kept"), (0, "poor meshes rejected")):
        m = label == lab
        q, c = (kept[m], chain[m]) if lab else (~kept[m], ~chain[m])
        print(
            f"{what}: quality {q.sum()}/{m.sum()} = {_share(q)}, all rules {c.sum()} = {_share(c)}"
        )
    print(f"\n{'faces (target)':16s} {'n':>5s} {'quality':>8s} {'all rules':>9s}  share rejected")
    tgt = defaultdict(list)
    for i, r in enumerate(rows):
        if r["label"] == 0:
            tgt[r["target"]].append(i)
    for t, ix in sorted(tgt.items()):
        name = "as in corpus" if t == -1 else str(t)
        print(f"{name:16s} {len(ix):5d} {_share(~kept[ix]):>8s} {_share(~chain[ix]):>9s}")
    for kind in ("scan", "dense", "mirrored", "mc", "remesh"):
        ix = [i for i, r in enumerate(rows) if r["kind"] == kind]
        if ix:
            print(f"kind {kind:11s} {len(ix):5d} {_share(~kept[ix]):>8s} {_share(~chain[ix]):>9s}")
    print("\nartist files lost (held-out score; the inputs that pushed it down most):")
    for i in np.argsort(s, kind="stable"):
        r = rows[i]
        if r["label"] == 1 and not chain[i]:
            why = explain(r, 3, models[r["group"]]) if not kept[i] else apply_filters(r, others)[0]
            print(f"  {s[i]:.3f}  {r['name']}  faces={r['num_faces']}  {why}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", type=Path, default=ROOT.parent / "shared" / "corpus")
    ap.add_argument("--cache", type=Path, help="read/write the measured samples here (JSON)")
    ap.add_argument("--threshold", type=float, default=FilterConfig().min_quality)
    ap.add_argument("--write", action="store_true", help="write bptdata/quality_model.json")
    ap.add_argument("--decisions", type=Path, help="a curator's decisions (bptdata review)")
    ap.add_argument("--dataset", type=Path, help="the dataset decided on [the decisions' folder]")
    ap.add_argument("--decision-share", type=float, default=0.25,
                    help="the decided meshes' share of the total weight")  # fmt: skip
    ap.add_argument("--out", type=Path, help="write the fitted model here (for a pipeline TOML)")
    args = ap.parse_args(argv)
    if args.cache and args.cache.exists():
        rows = json.loads(args.cache.read_text())
    else:
        rows = build(args.corpus)
        if args.cache:
            args.cache.write_text(json.dumps(rows, default=float))
    x = matrix(rows)
    y = np.array([r["label"] for r in rows], dtype=np.float64)
    print(f"{len(rows)} samples: {int(y.sum())} artist, {int(len(y) - y.sum())} poor")
    held_out, models = loso(rows, x, y)
    weigh = weights
    if args.decisions:
        print("\n=== before: the corpus alone ===")
    tables(rows, held_out, args.threshold, models)
    if args.decisions:
        mine = decided_rows(args.decisions, args.dataset or args.decisions.parent)
        if not mine:
            print(f"{args.decisions}: no decided mesh could be measured", file=sys.stderr)
            return 1
        weigh = weights_with_decisions(args.decision_share)
        n = len(rows)
        rows = rows + mine
        x = matrix(rows)
        y = np.array([r["label"] for r in rows], dtype=np.float64)
        print(f"\n=== after: with {len(mine)} decided meshes ({args.decisions}) ===")
        held_out, models = loso(rows, x, y, weigh)
        tables(rows[:n], held_out[:n], args.threshold, {g: models[g] for g in models})
        shipped = score_features(x[n:], json.loads(MODEL_PATH.read_text()))
        decided_table(rows[n:], shipped, held_out[n:], args.threshold)
    model = fit(x, y, weigh(rows))
    terms = np.abs(np.array(model["w1"])) + np.bincount(
        np.triu_indices(len(FEATURES))[0], np.abs(model["w2"]), len(FEATURES)
    )
    print("\n|weights| per input, its own and its products' (all data):")
    for name, t in zip(FEATURES, terms):
        print(f"  {name:24s} {t:7.3f}")
    model["threshold"] = args.threshold
    model["fitted_by"] = "scripts/fit_quality.py" + (
        f" --decisions {args.decisions}" if args.decisions else ""
    )
    if args.write:
        MODEL_PATH.write_text(json.dumps(model, indent=1) + "\n")
        print(f"wrote {MODEL_PATH}")
    if args.out:
        args.out.write_text(json.dumps(model, indent=1) + "\n")
        print(f"wrote {args.out} (name it in a pipeline TOML: [filters] quality_model = ...)")
    return 0 if all(math.isfinite(t) for t in model["w1"] + model["w2"]) else 1


if __name__ == "__main__":
    sys.exit(main())
