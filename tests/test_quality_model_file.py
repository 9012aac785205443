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
