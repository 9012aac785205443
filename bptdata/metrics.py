"""Per-mesh measurements that separate artist meshes from scans and marching-cubes output.

Each function is pure and vectorized over a quantized mesh: ``vertices`` (V, 3) integers in
``[0, 2**bits)`` and ``faces`` (F, 3) indices, every vertex referenced (what
:func:`bptdata.quantize.preprocess` returns). :func:`measure` gathers them into one flat dict whose
keys are :data:`~bptdata.schema.METRIC_FIELDS`, the metric columns of a meshes dataset
(docs/dataset-format.md lists them).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from .meshgraph import count_components, unique_edges
from .quality import measure_quality
from .quality_model import quality_score
from .schema import METRIC_FIELDS, METRIC_NAMES  # noqa: F401  (the columns measure() fills)

try:  # the C fast path of the core measures (bptdata/_mesh.c): the same values bit for bit
    from . import _mesh
except ImportError:  # pragma: no cover - built without a C compiler
    _mesh = None


#: 1 - |sum of unit normals| / count below this: the faces around a vertex are coplanar
FLAT_TOL = 1e-9
#: a raw coordinate within this fraction of the grid step of a grid plane is on the lattice
LATTICE_TOL = 1e-3


def edge_length_cv(vertices: np.ndarray, edges: np.ndarray) -> float:
    """Coefficient of variation (std / mean) of edge lengths: ~0.3 for scans, >1 for artist meshes."""
    if len(edges) == 0:
        return math.nan
    v = np.asarray(vertices, dtype=np.float64)
    d = v[edges[:, 0]] - v[edges[:, 1]]
    length = np.sqrt((d * d).sum(axis=1))
    mean = length.mean()
    return float(length.std() / mean) if mean > 0 else math.nan


def valence_stats(edges: np.ndarray, num_vertices: int) -> tuple[float, float, float]:
    """Mean, standard deviation and valence-6 share of vertex valence."""
    if num_vertices == 0:
        return math.nan, math.nan, math.nan
    val = np.bincount(edges.reshape(-1), minlength=num_vertices)
    return float(val.mean()), float(val.std()), float((val == 6).mean())


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals (F, 3) float64; zero rows for zero-area faces."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a = v[f[:, 0]]
    u = v[f[:, 1]] - a
    w = v[f[:, 2]] - a
    n = np.empty_like(u)  # u x w, without np.cross's axis shuffling
    n[:, 0] = u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1]
    n[:, 1] = u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2]
    n[:, 2] = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    norm = np.sqrt((n * n).sum(axis=1))
    ok = norm > 0
    np.divide(n, norm[:, None], out=n, where=ok[:, None])
    if not ok.all():
        n[~ok] = 0.0
    return n


def flat_vertex_share(
    vertices: np.ndarray, faces: np.ndarray, edges: np.ndarray, counts: np.ndarray
) -> float:
    """Share of interior vertices whose incident faces all lie in one plane.

    Such a vertex could be removed without changing the surface: artist meshes have almost
    none, marching cubes and remeshers fill flat regions with them (over-tessellation).
    """
    nv = len(vertices)
    if nv == 0 or len(faces) == 0:
        return math.nan
    n = face_normals(vertices, faces)
    f = np.asarray(faces, dtype=np.int64).reshape(-1)
    # per vertex, the sum of its faces' normals, added in face order (one bincount over the
    # (corner, axis) pairs: bin 3 * vertex + axis)
    bins = (f[:, None] * 3 + np.arange(3)).reshape(-1)
    s = np.bincount(bins, weights=np.repeat(n, 3, axis=0).reshape(-1), minlength=3 * nv)
    s = s.reshape(nv, 3)
    k = np.bincount(f, minlength=nv)
    boundary = np.zeros(nv, dtype=bool)
    boundary[edges[counts == 1].reshape(-1)] = True
    interior = (~boundary) & (k >= 3)
    if not interior.any():
        return 0.0
    mag = np.sqrt((s * s).sum(axis=1))
    flat = interior & (mag >= k * (1.0 - FLAT_TOL))
    return float(flat.sum() / interior.sum())


def lattice_share(raw_vertices: np.ndarray, min_levels: int = 8) -> float:
    """Share of vertices with at least two raw coordinates on one regular grid per axis.

    Raw marching-cubes output puts every vertex on a grid edge, so two of its three coordinates
    are grid values. Per axis, the grid step is the median gap between coordinate values that
    at least three vertices share; an axis with fewer than ``min_levels`` such values has no grid.

    Parameters
    ----------
    raw_vertices : (V, 3) float
        Coordinates as loaded (before quantization).
    """
    v = np.asarray(raw_vertices, dtype=np.float64)
    if len(v) == 0:
        return math.nan
    lo = v.min(axis=0)
    extent = float((v.max(axis=0) - lo).max())
    if not extent > 0:
        return 0.0
    u = (v - lo) / extent
    rounded = np.round(u, 9)
    ordered = np.sort(rounded, axis=0)
    # per axis, the values at least three vertices share: in sorted order, a run start whose
    # value recurs two places on
    first = np.ones_like(ordered, dtype=bool)
    first[1:] = ordered[1:] != ordered[:-1]
    shared = first[:-2] & (ordered[2:] == ordered[:-2])
    origin, step = np.zeros(3), np.full(3, np.inf)  # an axis without a grid: r = 0, never on
    for axis in np.flatnonzero(shared.sum(axis=0) >= min_levels):
        levels = ordered[:-2, axis][shared[:, axis]]
        gaps = np.diff(levels)
        h = float(np.partition(gaps, len(gaps) // 2)[len(gaps) // 2])  # a median, cheaply
        if h > 0:
            origin[axis], step[axis] = levels[0], h
    if not np.isfinite(step).any():
        return 0.0
    r = (rounded - origin) / step
    on = (np.abs(r - np.round(r)) < LATTICE_TOL) & np.isfinite(step)
    return float((on.sum(axis=1) >= 2).mean())


def closest_point_distance(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Distance from each point (N, 3) to its triangle (N, 3, 3) (Ericson's region test)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, points - a
    d1 = (ab * ap).sum(1)
    d2 = (ac * ap).sum(1)
    bp = points - b
    d3 = (ab * bp).sum(1)
    d4 = (ac * bp).sum(1)
    cp = points - c
    d5 = (ab * cp).sum(1)
    d6 = (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        res = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    cases = [
        ((d1 <= 0) & (d2 <= 0), a),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t_ab[:, None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t_ac[:, None]),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + (c - b) * t_bc[:, None]),
    ]
    done = np.zeros(len(points), dtype=bool)
    for mask, where in cases:
        m = mask & ~done
        res[m] = where[m]
        done |= m
    bad = ~np.isfinite(res).all(axis=1)  # zero-area triangle: nearest corner
    if bad.any():
        dist = np.stack([np.linalg.norm(points - t, axis=1) for t in (a, b, c)], axis=1)
        res[bad] = tri[bad, dist[bad].argmin(axis=1)]
    return np.linalg.norm(points - res, axis=1)


def decimation_residual(
    vertices: np.ndarray,
    faces: np.ndarray,
    fraction: float = 0.1,
    k: int = 4,
    max_points: int = 1024,
    impl: str = "auto",
) -> float:
    """Mean distance of the vertices to a quadric decimation to ``fraction`` of the faces.

    Relative to the bounding-box diagonal. Over-tessellated meshes (scans, remeshes) lose almost
    nothing; low-poly artist meshes lose a lot. Uses fast-simplification; the distance of each
    vertex is to the nearest of the ``k`` decimated faces whose centroids are closest, over at
    most ``max_points`` vertices taken at an even stride (deterministic). ``impl="auto"``
    computes the point-to-face distances in C where built (the same values bit for bit as
    :func:`closest_point_distance`, tested), ``"numpy"`` with it.
    """
    import fast_simplification

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) < 4:
        return math.nan
    dv, df = fast_simplification.simplify(
        v.astype(np.float32), f.astype(np.int32), target_reduction=1.0 - fraction
    )
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    if len(df) == 0 or not diag > 0:
        return math.nan
    dv = np.asarray(dv, dtype=np.float64)
    tri = dv[np.asarray(df, dtype=np.int64)]
    if len(v) > max_points:
        v = v[np.linspace(0, len(v) - 1, max_points).astype(np.int64)]
    kk = min(k, len(tri))
    _, idx = cKDTree(tri.mean(axis=1)).query(v, k=kk)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(v), kk)
    if impl == "auto" and _mesh is not None:
        v, tri, idx = (np.ascontiguousarray(x) for x in (v, tri, idx))
        d = np.frombuffer(_mesh.closest_distances(v, tri, idx), dtype=np.float64)
    else:
        d = closest_point_distance(np.repeat(v, kk, axis=0), tri[idx.reshape(-1)])
    d = d.reshape(len(v), kk).min(axis=1)
    return float(d.mean() / diag)


def topology(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """pymeshlab's topological measures: non-manifold vertices, genus, holes."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(
        pymeshlab.Mesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int32))
    )
    m = ms.get_topological_measures()
    return {
        "nonmanifold_vertices": int(m["non_two_manifold_vertices"]),
        "genus": int(m["genus"]),
        "holes": int(m["number_holes"]),
    }


def _core_numpy(vertices: np.ndarray, faces: np.ndarray, raw_vertices: np.ndarray) -> dict:
    """The measures bptdata/_mesh.c computes in one pass, with the numpy functions above."""
    nv = len(vertices)
    fv = np.asarray(vertices, dtype=np.float64)  # shared by the geometric measures
    edges, counts = unique_edges(faces, max(nv, 1))
    vmean, vstd, v6 = valence_stats(edges, nv)
    return {
        "num_edges": len(edges),
        "boundary_edges": int((counts == 1).sum()),
        "nonmanifold_edges": int((counts > 2).sum()),
        "components": count_components(edges, nv),
        "edge_length_cv": edge_length_cv(fv, edges),
        "valence_mean": vmean,
        "valence_std": vstd,
        "valence6_share": v6,
        "flat_vertex_share": flat_vertex_share(fv, faces, edges, counts),
        "lattice_share": lattice_share(raw_vertices),
    }


def measure(
    vertices: np.ndarray,
    faces: np.ndarray,
    raw_vertices: np.ndarray,
    faces_raw: int,
    collapsed: int,
    *,
    duplicate_faces: int = 0,
    decimate_fraction: float = 0.1,
    decimate_min_faces: int = 2000,
    with_topology: bool = False,
    decimate_max_edge_cv: float = 0.0,
    impl: str = "auto",
    score: bool = True,
    quality: bool = True,
    mesh_nodes: int = 0,
    materials: int = 0,
) -> dict:
    """Every metric of :data:`METRIC_FIELDS` for one quantized mesh.

    The arguments after ``collapsed`` are keyword-only (ingest passes its ``[metrics]``
    section's values by name).

    Parameters
    ----------
    vertices : (V, 3) int
        Quantized vertices, every one referenced.
    faces : (F, 3) int
        Quantized faces.
    raw_vertices : (V0, 3) float
        Vertices as loaded (for the lattice measure).
    faces_raw : int
        Faces as loaded.
    collapsed, duplicate_faces : int
        Faces quantization made degenerate, and repeats dropped after it.
    decimate_fraction, decimate_min_faces : float, int
        The decimation residual is measured at this fraction of the faces, on meshes with at
        least this many faces (NaN below).
    decimate_max_edge_cv : float
        When > 0, measure the decimation residual only on meshes whose edge-length CV is below
        it (NaN above): the only ones the ``overtessellated`` rule can reject.
    with_topology : bool
        Also run pymeshlab's topological measures (else -1).
    impl : {"auto", "numpy"}
        ``auto`` measures edges, parts, edge lengths, valence, flatness, the lattice and the
        quality measures in C where it is built and takes the input (the same values bit for
        bit, tested), ``numpy`` with the functions above and bptdata.quality's (the reference).
    score : bool
        Also compute the ``quality`` score (else NaN; scripts/fit_quality.py fits it).
    quality : bool
        Measure :data:`~bptdata.schema.QUALITY_FIELDS` at all (else absent: ingest adds them
        with :func:`add_quality` only to meshes the cheaper rules keep).
    mesh_nodes, materials : int
        The file's own evidence (:class:`bptdata.io.scene.RawMesh`), stored as they are (0:
        the file or its loader does not say).
    """
    if impl not in ("auto", "numpy"):
        raise ValueError(f"impl must be 'auto' or 'numpy', not {impl!r}")
    nf = len(faces)
    core = None
    if impl == "auto" and _mesh is not None:
        core = _mesh.metrics(
            np.ascontiguousarray(vertices, dtype=np.int16),
            np.ascontiguousarray(faces, dtype=np.int32),
            np.ascontiguousarray(raw_vertices, dtype=np.float64),
            1.0 - FLAT_TOL,
            LATTICE_TOL,
            8,
        )
    if core is None:
        core = _core_numpy(vertices, faces, raw_vertices)
    ne, nonman = core["num_edges"], core["nonmanifold_edges"]
    out = {
        "faces_raw": int(faces_raw),
        "vertices_raw": int(len(raw_vertices)),
        "collapsed_faces": int(collapsed),
        "collapsed_share": float(collapsed / faces_raw) if faces_raw else math.nan,
        "duplicate_faces": int(duplicate_faces),
        "num_edges": ne,
        "boundary_edges": core["boundary_edges"],
        "nonmanifold_edges": nonman,
        "nonmanifold_edge_share": float(nonman / ne) if ne else math.nan,
        "components": core["components"],
        "edge_length_cv": core["edge_length_cv"],
        "valence_mean": core["valence_mean"],
        "valence_std": core["valence_std"],
        "valence6_share": core["valence6_share"],
        "flat_vertex_share": core["flat_vertex_share"],
        "lattice_share": core["lattice_share"],
        "decimation_residual": math.nan,
        "nonmanifold_vertices": -1,
        "genus": -1,
        "holes": -1,
        "refused_references": 0,
        "mesh_nodes": int(mesh_nodes),
        "materials": int(materials),
    }
    cv = out["edge_length_cv"]
    if nf >= decimate_min_faces and (decimate_max_edge_cv <= 0 or cv < decimate_max_edge_cv):
        out["decimation_residual"] = decimation_residual(
            vertices, faces, decimate_fraction, impl=impl
        )
    if with_topology and nf:
        out.update(topology(vertices, faces))
    if quality:
        add_quality(out, vertices, faces, impl, score)
    return out


def add_quality(
    m: dict,
    vertices: np.ndarray,
    faces: np.ndarray,
    impl: str = "auto",
    score: bool = True,
    model: str = "",
) -> dict:
    """Add bptdata.quality's measures and the ``quality`` score to ``m`` (measure()'s dict);
    ``model``: the quality model file (default: the shipped one)."""
    m.update(measure_quality(vertices, faces, impl))
    nf = len(faces)
    nv = len(vertices)
    m["quality"] = (
        quality_score({**m, "num_faces": nf, "num_vertices": nv}, model)
        if score and nf
        else math.nan
    )
    return m
