"""The sizeable parts of a mesh, for scoring a file by its most modelled part.

A modeller's file often joins a made part with one that looks reduced (a cactus's blades beside
its body, a vine's decimated leaves): scored whole, the reduced part's measures pull the file
among the scans. Ingest therefore also measures each sizeable connected part as a mesh of its
own (:func:`add_part_scores`, after :func:`bptdata.metrics.add_quality`), and the file's
``quality`` is the best of the whole's score and its parts' (scripts/fit_quality.py validates
it that way; docs/pipeline.md has the tables).
A reduced scan is one part, or parts that each look reduced, so it gains little.
"""

from __future__ import annotations

import numpy as np

from .meshgraph import component_roots, unique_edges
from .metrics import measure
from .quality_model import quality_score
from .quantize import discretize, normalize, preprocess

#: a part is measured alone from this many faces and this share of the file's faces: smaller
#: ones say too little, and a file's score should not rest on a small detail of it
PART_MIN_FACES, PART_MIN_SHARE = 40, 0.1


def sizeable_parts(
    raw_vertices: np.ndarray,
    raw_faces: np.ndarray,
    q_vertices: np.ndarray,
    q_faces: np.ndarray,
    bits: int,
) -> list[np.ndarray]:
    """The raw faces (each (F_i, 3), indices into ``raw_vertices``) of every sizeable connected
    part of the quantized mesh ``q_vertices, q_faces`` (:func:`bptdata.quantize.preprocess` of
    the raw mesh at ``bits``); empty when it is one part.

    Parts are the quantized mesh's (faces joined where they share a vertex), so what the
    quantization welds is one part; a raw face belongs to the part of its first vertex's cell.
    """
    nv, nf = len(q_vertices), len(q_faces)
    if nv == 0 or nf == 0:
        return []
    qf = np.asarray(q_faces, dtype=np.int64)
    root = component_roots(unique_edges(qf, nv)[0], nv)
    face_root = root[qf[:, 0]]
    names, counts = np.unique(face_root, return_counts=True)
    if len(names) < 2:
        return []
    big = names[counts >= max(PART_MIN_FACES, PART_MIN_SHARE * nf)]
    if len(big) == 0:
        return []
    # each raw vertex's quantized cell, looked up among the quantized vertices
    n = 1 << bits
    key = lambda q: (q[:, 0] * n + q[:, 1]) * n + q[:, 2]  # noqa: E731
    qkey = key(np.asarray(q_vertices, dtype=np.int64))
    order = np.argsort(qkey)
    rkey = key(discretize(normalize(raw_vertices), bits).astype(np.int64))
    at = order[np.minimum(np.searchsorted(qkey[order], rkey), nv - 1)]
    vertex_root = np.where(qkey[at] == rkey, root[at], -1)
    rf = np.asarray(raw_faces, dtype=np.int64).reshape(-1, 3)
    raw_root = vertex_root[rf[:, 0]]
    return [rf[raw_root == r] for r in big]


def part_metrics(
    raw_vertices: np.ndarray,
    part_faces: np.ndarray,
    bits: int,
    drop_duplicate_faces: bool = True,
    impl: str = "auto",
) -> dict | None:
    """The model's measures of one part (raw faces into ``raw_vertices``) as if it were a file
    of its own: normalized and quantized alone (None when under 4 faces survive)."""
    used = np.unique(part_faces)
    v = np.asarray(raw_vertices, dtype=np.float64)[used]
    f = np.searchsorted(used, part_faces)
    q = preprocess(v, f, bits, drop_duplicate_faces)
    if len(q.faces) < 4:
        return None
    m = measure(
        q.vertices,
        q.faces,
        v,
        len(f),
        q.collapsed,
        duplicate_faces=len(f) - q.collapsed - len(q.faces),
        decimate_min_faces=1 << 62,  # the residual is no input of the model
        impl=impl,
        score=False,
    )
    m["num_faces"], m["num_vertices"] = len(q.faces), len(q.vertices)
    return m


def add_part_scores(
    m: dict,
    raw_vertices: np.ndarray,
    raw_faces: np.ndarray,
    q_vertices: np.ndarray,
    q_faces: np.ndarray,
    bits: int,
    drop_duplicate_faces: bool = True,
    impl: str = "auto",
    model: str = "",
) -> dict:
    """Raise ``m["quality"]`` (:func:`bptdata.metrics.add_quality`'s, of the whole) to the best
    sizeable part's score, the part's metrics in ``m["quality_part"]`` (not a column: a reject's
    detail names its measures). The raw mesh is the file as loaded, ``q_vertices, q_faces`` its
    quantization at ``bits``; ``model``: a quality model file (default: the shipped one)."""
    m.pop("quality_part", None)
    if not m.get("quality", -1.0) >= 0:  # not scored (NaN) or not measured
        return m
    for pf in sizeable_parts(raw_vertices, raw_faces, q_vertices, q_faces, bits):
        part = part_metrics(raw_vertices, pf, bits, drop_duplicate_faces, impl)
        s = quality_score(part, model) if part else -1.0
        if s > m["quality"]:
            m["quality"], m["quality_part"] = s, part
    return m
