"""Fit the quality model (bptdata/quality_model.json) and validate it by held-out groups.

The data is scripts/quality_data.py's: every artist file of ../shared/corpus (label 1) and the
reduced scans, sculpts and remeshes it makes (label 0), each in a group: an artist pack or kit
with everything made from its files, a scan or sculpt source with every mesh derived from it.
The generated positives (scripts/quality_primitives.py: an editor's primitives made organic)
join every training fold and are never held out or scored (``--no-generated`` leaves them out).
Validation holds out one group at a time, fits on the rest and scores the group; the tables
(scripts/quality_tables.py) report per class, per artist pack and per reduction tool, beside a
public baseline (a random forest over 18 topology features, UV islands among them) fitted on
the same folds. The held-out votes calibrate the shipped score (Platt scaling of their logit):
``quality`` near 0.9 means about nine in ten such meshes were artist-made on the folds.
Deterministic (seeded).

With ``--decisions DATASET/review.jsonl`` (``bptdata review``'s decisions) the curator's meshes
join the data (scripts/quality_decisions.py), with ``--decision-share`` of the total weight; the
tables are printed again with them, and the decided meshes' side of the default cut under the
shipped model and held out; ``--out FILE`` writes the refitted model where a pipeline TOML names
it (``[filters] quality_model = "FILE"``).

Usage: python scripts/fit_quality.py [--cache /work/cache-q] [--baseline] [--write]
       python scripts/fit_quality.py --cached --without local   (an ablation; --evidence)
       python scripts/fit_quality.py --cached --no-generated --seed 25   (an ablation, a seed)
       python scripts/fit_quality.py --cache DIR --decisions DATASET/review.jsonl --out model.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from quality_data import samples  # noqa: E402
from quality_decisions import decided_rows, decided_table, with_decisions  # noqa: E402
from quality_tables import report  # noqa: E402

from bptdata.quality_local import LOCAL_NAMES  # noqa: E402
from bptdata.quality_model import (  # noqa: E402
    EVIDENCE,
    FEATURES,
    MISSING,
    MODEL_PATH,
    features,
    score_features,
)
from bptdata.quality_topology import TOPOLOGY_NAMES  # noqa: E402

#: the forest: trees, their depth at most, and rows a leaf holds at least (about 550 KB of JSON)
TREES, DEPTH, LEAF = 80, 12, 2
#: measure groups that ``--without`` leaves out (the ablation)
GROUPS = {"local": LOCAL_NAMES, "topology": TOPOLOGY_NAMES, "evidence": EVIDENCE}
#: the artist rows' share of the total weight (each group an equal part of it)
ARTIST_WEIGHT = 0.5
#: the scan and sculpt sources' share of the poor rows' weight (each source an equal part of
#: it), the artist remeshes' groups the rest: 8 sources among 28 poor groups, they had 29 %
#: when every poor group weighed the same, and they are the poor meshes the world has
SCAN_SHARE = 0.5
#: the share of the inputs each split draws from (scikit-learn's max_features): with this
#: and SCAN_SHARE, five seeds rejected more scan-derived meshes held out than with the square
#: root and equal poor groups (97.6 against 97.3 %, the worst tool 95.4 against 93.9 %)
MAX_FEATURES = 0.3
#: a poor group's weight on its corpus files as they are
CORPUS_SHARE = 0.5
SEED = 24


def matrix(rows: list[dict], without=()) -> np.ndarray:
    """The model's inputs (N, len(FEATURES)); the groups ``without`` all MISSING (never split on)."""
    x = np.array([features(r) for r in rows], dtype=np.float64)
    for g in without:
        x[:, [FEATURES.index(n) for n in GROUPS[g]]] = np.nan
    return np.where(np.isnan(x), MISSING, x)


def forest(x: np.ndarray, y: np.ndarray, w: np.ndarray, seed: int = SEED):
    """An extremely randomized forest (scikit-learn) on rows ``x`` weighted by ``w``: random
    split points generalize to unseen packs better than a random forest's best ones."""
    from sklearn.ensemble import ExtraTreesClassifier

    f = ExtraTreesClassifier(
        n_estimators=TREES,
        max_depth=DEPTH,
        min_samples_leaf=LEAF,
        max_features=MAX_FEATURES,
        random_state=seed,
    )
    return f.fit(x, y, sample_weight=w)


def export(f) -> dict:
    """The forest as :mod:`bptdata.quality_model` reads it: every tree's nodes end to end."""
    keys = {"feature": [], "threshold": [], "right": [], "value": [], "roots": []}
    for est in f.estimators_:
        t = est.tree_
        off = len(keys["feature"])
        keys["roots"].append(off)
        leaf = t.children_left < 0
        inner = np.flatnonzero(~leaf)
        assert (t.children_left[inner] == inner + 1).all()  # depth first: left is the next
        # the largest float32 at or below each threshold splits float32 inputs the same
        thr = t.threshold.astype(np.float32)
        thr = np.where(thr > t.threshold, np.nextafter(thr, np.float32(-np.inf)), thr)
        keys["feature"] += np.where(leaf, -1, t.feature).tolist()
        # written as float32's shortest decimal: bptdata.quality_model reads it back as float32
        keys["threshold"] += [float(str(c)) if c else 0 for c in np.where(leaf, 0, thr)]
        # the right child as an offset from its parent (short numbers), 0 at a leaf
        keys["right"] += np.where(leaf, 0, t.children_right - np.arange(len(leaf))).tolist()
        v = t.value[:, 0, :]
        keys["value"] += (v[:, 1] / v.sum(axis=1)).round(4).tolist()
    return {"features": FEATURES, **keys}


def vote(x: np.ndarray, model) -> np.ndarray:
    """The held-out logit of the forest's vote (N,)."""
    p = np.clip(model.predict_proba(x)[:, 1], 1e-3, 1 - 1e-3)
    return np.log(p / (1 - p))


def weights(rows: list[dict]) -> np.ndarray:
    """Each artist group an equal share of ARTIST_WEIGHT (its files equal within it); of the
    rest, each scan or sculpt source an equal share of SCAN_SHARE and each other poor group
    (an artist pack's remeshes) an equal share of what is left: a big pack or a scan with
    many reductions does not outweigh the others. Within a poor group its corpus files as
    they are take CORPUS_SHARE (real meshes, not what the script made of them)."""
    y = np.array([r["label"] for r in rows])
    groups = np.array([r["group"] for r in rows])
    orig = np.array([r["target"] == -1 for r in rows])
    scan = np.char.startswith(groups.astype(str), "scan:")
    poor = 1 - ARTIST_WEIGHT
    w = np.zeros(len(rows))
    for lab, sel, share in (
        (1, y == 1, ARTIST_WEIGHT),
        (0, (y == 0) & scan, poor * SCAN_SHARE),
        (0, (y == 0) & ~scan, poor * (1 - SCAN_SHARE)),
    ):
        gs = sorted(set(groups[sel]))
        for g in gs:
            m = (groups == g) & sel
            part = share / len(gs)
            if lab == 0 and (m & orig).any() and (m & ~orig).any():
                w[m & orig] = CORPUS_SHARE * part / (m & orig).sum()
                w[m & ~orig] = (1 - CORPUS_SHARE) * part / (m & ~orig).sum()
            else:
                w[m] = part / m.sum()
    return w * len(rows)


def held_out(rows, fit_one, score_one) -> np.ndarray:
    """Each group's rows scored by a model fitted without that group (N,); the generated rows
    are never held out (they train every fold) and score 0."""
    groups = np.array([r["group"] for r in rows])
    out = np.zeros(len(rows))
    for g in sorted({r["group"] for r in rows if r["kind"] != "generated"}):
        held = groups == g
        model = fit_one([r for r, h in zip(rows, held) if not h], ~held)
        out[held] = score_one(model, held)
    return out


def platt(s: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(a, b) with sigmoid(a * s + b) the share of artist rows among rows of logit ``s``
    (maximum likelihood, unweighted: the folds' own mixture)."""
    a, b = 1.0, 0.0
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-np.clip(a * s + b, -60, 60)))
        g = np.array([((p - y) * s).sum(), (p - y).sum()])
        r = p * (1 - p)
        h = np.array([[(r * s * s).sum(), (r * s).sum()], [(r * s).sum(), r.sum()]])
        step = np.linalg.solve(h + 1e-9 * np.eye(2), g)
        a, b = a - step[0], b - step[1]
        if np.abs(step).max() < 1e-10:
            break
    return float(a), float(b)


def part_matrix(rows: list[dict], without=()) -> tuple[np.ndarray, np.ndarray]:
    """The inputs of every row's sizeable parts (P, len(FEATURES)) and each part's row (P,)."""
    own = [(i, p) for i, r in enumerate(rows) for p in r.get("parts", ())]
    if not own:
        return np.zeros((0, len(FEATURES))), np.zeros(0, dtype=np.int64)
    return matrix([p for _, p in own], without), np.array([i for i, _ in own])


def ours(rows, x, y, weigh=weights, seed=SEED, parts=None):
    """Held-out logits of the forest (``seed`` its random state): a row's is the best of its
    own and its parts' (``parts``: :func:`part_matrix`'s), as ingest scores a file."""
    px, owner = parts if parts is not None else part_matrix(rows)

    def fit_one(train, mask):
        return forest(x[mask], y[mask], weigh(train), seed)

    def score_one(model, held):
        s = np.full(len(rows), -np.inf)
        s[held] = vote(x[held], model)
        mine = held[owner]
        if mine.any():
            np.maximum.at(s, owner[mine], vote(px[mine], model))
        return s[held]

    return held_out(rows, fit_one, score_one)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", type=Path, default=ROOT.parent / "shared" / "corpus")
    ap.add_argument("--cache", type=Path, default=Path("/work/cache-q"))
    ap.add_argument("--baseline", action="store_true", help="also fit the random forest")
    ap.add_argument("--write", action="store_true", help="write bptdata/quality_model.json")
    ap.add_argument("--default", type=float, default=None, help="the default preset's cut")
    ap.add_argument("--strict", type=float, default=None, help="the strict preset's cut")
    ap.add_argument("--cached", action="store_true", help="only the meshes already made")
    ap.add_argument("--decisions", type=Path, help="a curator's decisions (bptdata review)")
    ap.add_argument("--dataset", type=Path, help="the dataset decided on [the decisions' folder]")
    ap.add_argument(
        "--decision-share", type=float, default=0.25, help="the decided meshes' share of weight"
    )
    ap.add_argument("--out", type=Path, help="write the fitted model here (for a pipeline TOML)")
    ap.add_argument(
        "--without", action="append", default=[], choices=sorted(GROUPS), help="ablation"
    )
    ap.add_argument(
        "--no-generated",
        action="store_true",
        help="without scripts/quality_primitives.py's positives (an ablation)",
    )
    ap.add_argument("--seed", type=int, default=SEED, help="the forest's seed (fold noise)")
    ap.add_argument(
        "--evidence", action="store_true", help="fit on the file's evidence too (not shipped)"
    )
    args = ap.parse_args(argv)
    if not args.evidence:  # held out it buys nothing (docs/pipeline.md): the shipped fit
        args.without.append("evidence")
    rows = samples(args.corpus, args.cache, make=not args.cached)
    # the generated positives train every fold and are never validated: after the corpus's rows
    gen = [r for r in rows if r["kind"] == "generated"]
    rows = [r for r in rows if r["kind"] != "generated"]
    n = len(rows)
    rows = rows + ([] if args.no_generated else gen)
    x = matrix(rows, args.without)
    y = np.array([r["label"] for r in rows], dtype=np.float64)
    print(f"{n} samples: {int(y[:n].sum())} artist, {int(n - y[:n].sum())} poor")
    if not args.no_generated:
        print(f"{len(rows) - n} generated positives (training only)")
    raw = ours(rows, x, y, seed=args.seed, parts=part_matrix(rows, args.without))[:n]
    a, b = platt(raw, y[:n])
    s = 1.0 / (1.0 + np.exp(-np.clip(a * raw + b, -60, 60)))
    base = None
    if args.baseline:
        from quality_baseline import forest_held_out

        base = forest_held_out(rows[:n], args.corpus, args.cache, held_out)
    if args.decisions:
        print("\n=== before: the corpus alone ===")
    cuts = report(rows[:n], s, base, args.default, args.strict)
    weigh = weights
    if args.decisions:
        mine = decided_rows(args.decisions, args.dataset or args.decisions.parent)
        if not mine:
            print(f"{args.decisions}: no decided mesh could be measured", file=sys.stderr)
            return 1
        weigh, m = with_decisions(weights, args.decision_share), len(rows)
        rows = rows + mine
        x = matrix(rows, args.without)
        y = np.array([r["label"] for r in rows], dtype=np.float64)
        print(f"\n=== after: with {len(mine)} decided meshes ({args.decisions}) ===")
        val = np.array([r.get("kind") != "generated" for r in rows])
        raw = ours(rows, x, y, weigh, args.seed, part_matrix(rows, args.without))
        a, b = platt(raw[val], y[val])
        s = 1.0 / (1.0 + np.exp(-np.clip(a * raw + b, -60, 60)))
        report(rows[:n], s[:n], None, cuts["default"], cuts["strict"])
        shipped = score_features(x[m:], json.loads(MODEL_PATH.read_text()))
        decided_table(rows[m:], shipped, s[m:], cuts["default"])
    final = forest(x, y, weigh(rows), args.seed)
    model = export(final)
    model["calibration"] = [a, b]
    gap = np.abs(score_features(x, model) - 1 / (1 + np.exp(-(a * vote(x, final) + b))))
    print(f"numpy against scikit-learn: largest score difference {gap.max():.2g}")
    if args.write:
        model["fitted_by"] = "scripts/fit_quality.py"
        model["cuts"] = cuts
        MODEL_PATH.write_text(json.dumps(model, separators=(",", ":")) + "\n")
        print(f"wrote {MODEL_PATH}")
    if args.out:
        args.out.write_text(json.dumps({**model, "fitted_by": "scripts/fit_quality.py"}) + "\n")
        print(f"wrote {args.out}")
    return 0 if all(math.isfinite(t) for t in model["threshold"]) else 1


if __name__ == "__main__":
    sys.exit(main())
