"""The model file scripts/fit_quality.py writes scores as scikit-learn's forest does (dev-only:
skipped without the ``fit`` extra), thresholds at float32 included."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from bptdata.quality_model import FEATURES, _walk, arrays

ROOT = Path(__file__).resolve().parent.parent


def test_exported_forest_votes_as_scikit_learn():
    ensemble = pytest.importorskip("sklearn.ensemble")
    sys.path.insert(0, str(ROOT / "scripts"))
    from fit_quality import export

    rng = np.random.default_rng(3)
    x = rng.normal(size=(400, len(FEATURES))).round(3)
    y = (x[:, 0] + 0.5 * x[:, 1] + rng.normal(scale=0.5, size=400) > 0).astype(int)
    f = ensemble.ExtraTreesClassifier(n_estimators=8, max_depth=6, random_state=0).fit(x, y)
    model = export(f)
    feat, thr, left, right, _, _ = arrays(model)
    inner = feat >= 0
    assert (left[inner] == np.flatnonzero(inner) + 1).all()
    # rows exactly at the stored thresholds: the hardest case for a rounded threshold
    at = x[:40].copy()
    for i, (k, t) in enumerate(zip(feat[inner][:40], thr[inner][:40])):
        at[i, k] = t
    rows = np.concatenate([x, at])
    ours = _walk(rows, model, False)[0]
    theirs = f.predict_proba(rows.astype(np.float32))[:, 1]
    assert np.abs(ours - theirs).max() < 1e-4  # the stored shares are rounded to 4 places


def test_meshes_made_for_the_fit_are_stored_in_one_order():
    # MeshLab's vertex clustering returns its vertices in a hash table's order, which changed
    # from run to run: the fit stores every mesh canonically, so a refit gives the same model
    sys.path.insert(0, str(ROOT / "scripts"))
    from quality_data import canonical

    rng = np.random.default_rng(5)
    v = rng.integers(0, 50, size=(30, 3)).astype(np.float64)
    f = np.array([rng.choice(30, 3, replace=False) for _ in range(40)])
    cv, cf = canonical(v, f)
    perm = rng.permutation(30)  # vertices reordered, faces reordered and rotated
    inv = np.argsort(perm)
    g = np.roll(inv[f], rng.integers(3), axis=1)[rng.permutation(40)]
    pv, pf = canonical(v[perm], g)
    assert np.array_equal(cv, pv) and np.array_equal(cf, pf)

    # the same vertices, and the same triangles each facing the same way
    def oriented(v, f):
        p = v[f]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        return sorted(map(tuple, np.round(np.c_[p.mean(axis=1), n], 6)))

    assert sorted(map(tuple, cv)) == sorted(map(tuple, v))
    assert oriented(cv, cf) == oriented(v, f)
    assert ((cf[:, 0] < cf[:, 1]) & (cf[:, 0] < cf[:, 2])).all()


def test_fit_weighs_groups_and_scan_sources_as_documented():
    pytest.importorskip("sklearn")
    sys.path.insert(0, str(ROOT / "scripts"))
    import fit_quality as fq

    def rows(group, label, n, corpus_files=0):
        return [
            {"group": group, "label": label, "target": -1 if i < corpus_files else 300}
            for i in range(n)
        ]

    data = (
        rows("kit-a", 1, 30)
        + rows("kit-b", 1, 3)
        + rows("scan:bunny", 0, 40, corpus_files=2)
        + rows("scan:camel", 0, 5)
        + rows("kit-a", 0, 9)  # a pack's remeshes: poor rows in an artist group
        + rows("kit-c", 0, 2)
        + rows("kit-d", 0, 7)
    )
    w = fq.weights(data) / len(data)
    g = np.array([f"{r['group']}/{r['label']}" for r in data])
    total = {k: w[g == k].sum() for k in set(g)}
    poor = 1 - fq.ARTIST_WEIGHT
    assert total["kit-a/1"] == pytest.approx(fq.ARTIST_WEIGHT / 2)
    assert total["kit-b/1"] == pytest.approx(fq.ARTIST_WEIGHT / 2)
    # the scan sources share SCAN_SHARE of the poor weight, however many remesh groups there are
    for s in ("scan:bunny/0", "scan:camel/0"):
        assert total[s] == pytest.approx(poor * fq.SCAN_SHARE / 2)
    for k in ("kit-a/0", "kit-c/0", "kit-d/0"):
        assert total[k] == pytest.approx(poor * (1 - fq.SCAN_SHARE) / 3)
    # within a source its corpus files as they are weigh CORPUS_SHARE of it
    bunny = w[g == "scan:bunny/0"]
    assert bunny[:2].sum() == pytest.approx(fq.CORPUS_SHARE * total["scan:bunny/0"])


def test_held_out_scores_take_each_file_s_best_part():
    pytest.importorskip("sklearn")
    sys.path.insert(0, str(ROOT / "scripts"))
    import fit_quality as fq

    rng = np.random.default_rng(0)
    n = 120
    y = (np.arange(n) % 2).astype(float)
    x = rng.random((n, len(fq.FEATURES)))
    x[:, 0] = np.where(y == 1, 0.6, 0.0) + 0.4 * rng.random(n)  # input 0 tells them apart
    rows = [
        {
            "group": f"g{i % 6}",
            "kind": "artist" if y[i] else "scan",
            "label": int(y[i]),
            "target": -1,
        }
        for i in range(n)
    ]
    px = x[[1, 2, 2]].copy()
    px[:, 0] = [0.95, 0.95, 0.05]  # row 1 (artist) and row 2 (poor) get a made-looking part
    owner = np.array([1, 2, 2])
    whole = fq.ours(rows, x, y, parts=(np.zeros((0, x.shape[1])), np.zeros(0, dtype=int)))
    best = fq.ours(rows, x, y, parts=(px, owner))
    others = np.setdiff1d(np.arange(n), owner)
    assert np.array_equal(best[others], whole[others])  # files without parts: as scored whole
    assert best[1] >= whole[1] and whole[2] < 0 < best[2]  # the best part's vote wins
