"""The public baseline beside bptdata's model: a random forest over 18 topology features, UV
islands among them, fitted on the same held-out folds (scikit-learn, the fit script's only).

The file's UV islands are counted as loaded (faces joined where they share a vertex with the
same position and texture coordinate); the meshes scripts/quality_data.py makes have none, so a
seeded half of the artist rows lose theirs too (train and test alike), or "has UVs" would be
the label.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from bptdata.meshgraph import count_components

SEED = 24
#: the share of artist rows whose UV islands are removed
REMOVED = 0.5


def uv_islands(path: Path) -> int:
    """UV islands over the file's geometries (0 without texture coordinates)."""
    import trimesh

    scene = trimesh.load_scene(path, process=False)
    total = 0
    for g in scene.geometry.values():
        uv = getattr(getattr(g, "visual", None), "uv", None)
        if uv is None or len(uv) != len(g.vertices) or not hasattr(g, "faces"):
            continue
        key = np.round(np.concatenate([g.vertices, uv], axis=1), 6)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        f = inv.reshape(-1)[np.asarray(g.faces)]
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        total += count_components(edges, int(inv.max()) + 1) if len(f) else 0
    return total


def islands(rows, corpus: Path, cache: Path) -> dict:
    """UV islands of every corpus file among ``rows`` (cached in ``cache/uv.json``)."""
    path = cache / "uv.json"
    known = json.loads(path.read_text()) if path.exists() else {}
    for r in rows:
        if r["target"] in (0, -1) and r["id"] not in known:
            try:
                known[r["id"]] = uv_islands(corpus / r["src"])
            except Exception:  # a file trimesh's scene loader refuses: no evidence
                known[r["id"]] = 0
    path.write_text(json.dumps(known))
    return known


def topology_features(r: dict, uv: int) -> list[float]:
    """The baseline's 18 inputs of one row."""
    nf, nv, ne = r["num_faces"], r["num_vertices"], max(r["num_edges"], 1)
    comp = max(r["components"], 1)
    return [
        math.log10(nf),
        math.log10(max(nv, 1)),
        nf / max(nv, 1),
        math.log10(comp),
        r["boundary_edges"] / ne,
        r["nonmanifold_edge_share"],
        r["valence_mean"],
        r["valence_std"],
        r["valence6_share"],
        r["edge_length_cv"],
        r["flat_vertex_share"],
        (nv - ne + nf) / comp,
        r["collapsed_share"],
        r["duplicate_faces"] / max(r["faces_raw"], 1),
        r["lattice_share"],
        math.log10(nf / comp),
        r["boundary_edges"] / comp,
        math.log10(1 + uv),
    ]


def forest_held_out(rows, corpus: Path, cache: Path, held_out) -> np.ndarray:
    """The forest's held-out probabilities (N,), fold by fold as ``held_out`` runs ours."""
    from fit_quality import weights
    from sklearn.ensemble import RandomForestClassifier

    uv = islands(rows, corpus, cache)
    rng = np.random.default_rng(SEED)
    drop = rng.random(len(rows)) < REMOVED
    x = np.array(
        [
            topology_features(r, 0 if (r["label"] and drop[i]) else uv.get(r["id"], 0))
            for i, r in enumerate(rows)
        ]
    )
    x = np.nan_to_num(x, nan=-1.0)
    y = np.array([r["label"] for r in rows])

    def fit_one(train, mask):
        f = RandomForestClassifier(n_estimators=100, min_samples_leaf=2, random_state=0)
        return f.fit(x[mask], y[mask], sample_weight=weights(train))

    return held_out(rows, fit_one, lambda m, held: m.predict_proba(x[held])[:, 1])
