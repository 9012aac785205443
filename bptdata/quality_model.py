"""The quality score: a small tree forest over bptdata.quality's measures, evaluated with numpy.

``quality_model.json`` (shipped in the package) holds the forest's trees as flat node arrays,
each tree depth first (per node: the input it splits on, -1 at a leaf, the threshold, the
right child's offset (the left is the next node), and the share of artist-made training
weight reaching it) and the calibration ``(a, b)`` that maps the forest's vote ``p`` to the
score ``sigmoid(a * logit(p) + b)``. ``scripts/fit_quality.py`` fits it (scikit-learn, there
only) on data that scripts/quality_data.py makes from ../shared/corpus: artist files against scans
and sculpts reduced by several tools, and remeshes. It validates it holding out one group at
a time (an artist pack, or a scan with everything made from it), beside a random-forest
baseline, and calibrates the score on those held-out folds: about nine in ten meshes scored
near 0.9 there were artist-made (docs/pipeline.md, "The quality score"). The
``decimated_scan`` filter rejects below ``[filters] min_quality``.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from importlib import resources

import numpy as np

from .quality import MEASURE_NAMES

#: the model's inputs, in order: bptdata.quality's measures, some of metrics.py's (no
#: absolute size: the reductions' face counts are chosen, not seen in the wild) and the
#: file's evidence (its materials and mesh nodes, log10)
FEATURES = [
    *MEASURE_NAMES,
    "edge_length_cv",
    "valence_mean",
    "valence_std",
    "valence6_share",
    "flat_vertex_share",
    "lattice_share",
    "boundary_edge_share",
    "nonmanifold_edge_share",
    "collapsed_share",
    "duplicate_share",
    "log_components",
    "faces_per_vertex",
    "euler_per_part",
    "log_materials",
    "log_mesh_nodes",
]
#: the inputs that come from the file's own evidence, not its geometry (missing where the file
#: or its loader says nothing; scripts/fit_quality.py removes them from a random half of the
#: rows, so that their presence is not the label)
EVIDENCE = ["log_materials", "log_mesh_nodes"]
#: what a missing input (NaN) becomes, in fitting and scoring alike
MISSING = -1.0
#: the shipped model (scripts/fit_quality.py writes it)
MODEL_PATH = resources.files("bptdata") / "quality_model.json"


def features(m: dict) -> list[float]:
    """The model's inputs :data:`FEATURES` from one mesh's metrics (NaN where not measured)."""
    ne = m.get("num_edges") or 0
    nf, nv = m.get("num_faces") or 0, m.get("num_vertices") or 0
    parts = max(m["components"], 1)
    derived = {
        "boundary_edge_share": m["boundary_edges"] / ne if ne else math.nan,
        "log_components": math.log10(parts),
        "duplicate_share": m["duplicate_faces"] / m["faces_raw"] if m["faces_raw"] else math.nan,
        "faces_per_vertex": nf / nv if nv else math.nan,
        "euler_per_part": (nv - ne + nf) / parts if nv else math.nan,
        "log_materials": math.log10(m["materials"]) if m.get("materials", 0) > 0 else math.nan,
        "log_mesh_nodes": math.log10(m["mesh_nodes"]) if m.get("mesh_nodes", 0) > 0 else math.nan,
    }
    out = []
    for name in FEATURES:
        x = derived[name] if name in derived else m.get(name, math.nan)
        out.append(math.nan if x is None else float(x))
    return out


def arrays(model: dict) -> tuple:
    """The forest's node arrays: feature, threshold, left, right, value (each (nodes,)) and
    roots (trees,). The file stores each tree depth first, so a split's left child is the next
    node and only the right one is written, as its offset from the split; thresholds are
    float32 (the largest at or below scikit-learn's: the same split for float32 inputs)."""
    feat = np.asarray(model["feature"], dtype=np.int64)
    thr = np.asarray(model["threshold"], dtype=np.float64).astype(np.float32).astype(np.float64)
    at = np.arange(len(feat))
    left = np.where(feat >= 0, at + 1, -1)
    right = np.where(feat >= 0, at + np.asarray(model["right"], dtype=np.int64), -1)
    return feat, thr, left, right, np.asarray(model["value"]), np.asarray(model["roots"])


def _walk(x: np.ndarray, model: dict, contrib: bool):
    """The forest's vote (N,) for rows ``x`` (N, len(FEATURES)), and with ``contrib`` each
    input's share of it (N, len(FEATURES)): the change of the artist share along each path at
    the splits on that input, averaged over the trees."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, len(FEATURES))
    # scikit-learn compares float32 inputs with float64 thresholds: the same here
    x = np.where(np.isnan(x), MISSING, x).astype(np.float32).astype(np.float64)
    feat, thr, left, right, value, roots = model.get("_np") or arrays(model)
    n = len(x)
    node = np.repeat(roots[None, :], n, axis=0)  # (N, T): each row's node in each tree
    rows = np.arange(n)[:, None]
    share = np.zeros((n, len(FEATURES))) if contrib else None
    while True:
        inner = left[node] >= 0
        if not inner.any():
            break
        f = feat[node]
        go = np.where(x[rows, np.maximum(f, 0)] <= thr[node], left[node], right[node])
        nxt = np.where(inner, go, node)
        if contrib:
            who = np.broadcast_to(rows, f.shape)[inner]
            np.add.at(share, (who, f[inner]), (value[nxt] - value[node])[inner])
        node = nxt
    vote = value[node].mean(axis=1)
    return vote, (share / len(roots) if contrib else None)


def score_features(x: np.ndarray, model: dict) -> np.ndarray:
    """Scores (N,) in 0..1 of a feature matrix (N, len(FEATURES)): the forest's vote,
    calibrated by the model's ``calibration`` (a, b) as ``sigmoid(a * logit(vote) + b)``."""
    p = np.clip(_walk(np.asarray(x, dtype=np.float64), model, False)[0], 1e-3, 1 - 1e-3)
    a, b = model.get("calibration", (1.0, 0.0))
    return 1.0 / (1.0 + np.exp(-(a * np.log(p / (1 - p)) + b)))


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
    if model.get("features") != FEATURES or "right" not in model:
        raise ValueError(f"{where}: fitted on other features; rerun scripts/fit_quality.py")
    model["_np"] = arrays(model)  # converted once per process
    return model


def quality_score(m: dict, model: str = "") -> float:
    """0..1, higher is more artist-like, from one mesh's metrics (:func:`features`);
    ``model``: a model file's path (default: the shipped model)."""
    return float(score_features(np.array(features(m)), load_model(model))[0])


def explain(m: dict, top: int = 3, model: dict | None = None) -> str:
    """The inputs that pushed the score down most, with their values (for a reject's detail);
    those of the part that gave the score where one did (``m["quality_part"]``)."""
    part = m.get("quality_part")
    x = np.array(features(part or m))
    t = _walk(x, model or load_model(), True)[1][0]
    order = [i for i in np.argsort(t, kind="stable")[:top] if t[i] < 0]
    said = ", ".join(f"{FEATURES[i]}={x[i]:.3g}" for i in order)
    return f"its best part ({part['num_faces']} faces) {said}" if part else said
