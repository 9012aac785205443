"""The quality score: a quadratic logistic model over bptdata.quality's measures, with numpy.

``quality_model.json`` (shipped in the package, about 7 KB) holds, per input of
:data:`FEATURES`, the value that fills a missing one (the training median) and the
standardization (mean, std); the weights of each standardized input ``z_i`` (``w1``) and of each
product ``z_i z_j``, i <= j (``w2``, in ``numpy.triu_indices`` order); and the intercept.
``scripts/fit_quality.py`` fits them on data it makes from ../shared/corpus (artist files against
decimated scans, a sculpt, symmetrized scans and remeshes) and validates them there leaving one
source out. Quadratic logistic rather than trees or a linear model: on that data it kept more
artist files and rejected more decimations held out (trees learned the sources; a linear model
cannot see that a symmetric mesh is no modeller's if its bends are smooth). The score is the
model's probability that a mesh is an artist's: 0..1, higher is more artist-like; the
``decimated_scan`` filter rejects below ``[filters] min_quality``.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from importlib import resources

import numpy as np

from .quality import MEASURE_NAMES

#: the model's inputs, in order: bptdata.quality's measures and some of metrics.py's (not the
#: face count: the decimations' counts are chosen, not seen in the wild)
FEATURES = [
    *MEASURE_NAMES,
    "edge_length_cv",
    "valence_std",
    "valence6_share",
    "flat_vertex_share",
    "boundary_edge_share",
    "nonmanifold_edge_share",
    "collapsed_share",
    "log_components",
]
#: the shipped model (scripts/fit_quality.py writes it)
MODEL_PATH = resources.files("bptdata") / "quality_model.json"


def features(m: dict) -> list[float]:
    """The model's inputs :data:`FEATURES` from one mesh's metrics (NaN where not measured)."""
    ne = m.get("num_edges") or 0
    derived = {
        "boundary_edge_share": m["boundary_edges"] / ne if ne else math.nan,
        "log_components": math.log10(max(m["components"], 1)),
    }
    out = []
    for name in FEATURES:
        x = derived[name] if name in derived else m.get(name, math.nan)
        out.append(math.nan if x is None else float(x))
    return out


def standardized(x: np.ndarray, model: dict) -> np.ndarray:
    """Rows ``x`` (N, len(FEATURES)) standardized: NaN takes the model's ``fill``; z is clipped
    to +-6 so one extreme value cannot decide alone."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, len(model["fill"]))
    x = np.where(np.isnan(x), np.asarray(model["fill"]), x)
    return np.clip((x - np.asarray(model["mean"])) / np.asarray(model["std"]), -6.0, 6.0)


def design(z: np.ndarray) -> np.ndarray:
    """The model's terms of standardized rows (N, k): z, then z_i z_j for i <= j."""
    i, j = np.triu_indices(z.shape[1])
    return np.concatenate([z, z[:, i] * z[:, j]], axis=1)


def terms(x: np.ndarray, model: dict) -> np.ndarray:
    """Each input's share of the logit (N, len(FEATURES)): its own terms, and half of each
    product with another input."""
    z = standardized(x, model)
    k = z.shape[1]
    i, j = np.triu_indices(k)
    prod = z[:, i] * z[:, j] * np.asarray(model["w2"])
    out = z * np.asarray(model["w1"])
    np.add.at(out.T, i, prod.T / 2)
    np.add.at(out.T, j, prod.T / 2)
    return out


def score_features(x: np.ndarray, model: dict) -> np.ndarray:
    """Scores (N,) in 0..1 of a feature matrix (N, len(FEATURES))."""
    w = np.concatenate([model["w1"], model["w2"]])
    logit = model["bias"] + design(standardized(x, model)) @ w
    return 1.0 / (1.0 + np.exp(-np.clip(logit, -60.0, 60.0)))


@lru_cache(maxsize=4)
def load_model(path: str = "") -> dict:
    """The shipped model, or the one in ``path`` (``[filters] quality_model``, written by
    ``scripts/fit_quality.py --out``); its feature list must be this module's (a stale file is
    an error)."""
    where = path or MODEL_PATH
    try:
        model = json.loads(where.read_text() if not path else open(path).read())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{where}: cannot read the quality model ({exc})") from None
    if model.get("features") != FEATURES:
        raise ValueError(f"{where}: fitted on other features; rerun scripts/fit_quality.py")
    return model


def quality_score(m: dict, model: str = "") -> float:
    """0..1, higher is more artist-like, from one mesh's metrics (:func:`features`);
    ``model``: a model file's path (default: the shipped model)."""
    return float(score_features(np.array(features(m)), load_model(model))[0])


def explain(m: dict, top: int = 3, model: dict | None = None) -> str:
    """The inputs that pushed the score down most, with their values (for a reject's detail)."""
    x = np.array(features(m))
    t = terms(x, model or load_model())[0]
    order = [i for i in np.argsort(t, kind="stable")[:top] if t[i] < 0]
    return ", ".join(f"{FEATURES[i]}={x[i]:.3g}" for i in order)
