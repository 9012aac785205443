"""Measures that tell a modeller's topology from a decimator's, and the quality score built on them.

A low-poly artist mesh is made of planned pieces: flat quads split in two, deliberate creases,
right angles, exact mirror halves. A scan or sculpt reduced by quadric decimation (QEM) has none
of that: its dihedral angles spread continuously, its triangles are irregular and its vertices sit
where the error quadrics put them, so no pair of faces is exactly coplanar and no half mirrors
the other on the 7-bit grid. :func:`measure_quality` computes these measures on a quantized mesh
(numpy reference; the C fast path in bptdata/_quality.c gives the same values bit for bit, tested),
and :func:`bptdata.quality_model.quality_score` combines them into a score in 0..1, higher is more
artist-like.
"""

from __future__ import annotations

import math

import numpy as np

from .meshgraph import interior_pairs, unique_edges
from .quality_local import LOCAL_NAMES, local_measures
from .quality_topology import TOPOLOGY_NAMES, topology_measures
from .schema import QUALITY_NAMES

try:  # the C fast path (bptdata/_quality.c)
    from . import _quality
except ImportError:  # pragma: no cover - built without a C compiler
    _quality = None

#: the measures :func:`measure_quality` returns (everything but the score); the C fast path
#: computes those before :data:`TOPOLOGY_NAMES` and :data:`LOCAL_NAMES`
MEASURE_NAMES = QUALITY_NAMES[:-1]
C_NAMES = [n for n in MEASURE_NAMES if n not in TOPOLOGY_NAMES and n not in LOCAL_NAMES]

#: dihedral angles (whole degrees) bounding "smooth" bends; above the upper one is a crease
SMOOTH_LO, CREASE = 2, 40
#: a corner within this many whole degrees of 90 is a right angle; under SLIVER, a sliver
RIGHT_TOL, SLIVER = 1, 10
#: the mode shares count what falls in this many of the commonest 1-degree bins
MODES = 8
#: ring_share: a crowded plane holds at least RING_MIN vertices, of a window of 2 * RING_HALF + 1
RING_MIN, RING_HALF = 4, 3


#: cos of 0, 1, ..., 180 degrees: angles are binned and compared by their cosines against this
#: table (no arccos), so numpy and C, which share it, agree to the bit
COS_DEG = np.cos(np.radians(np.arange(181, dtype=np.float64)))
_NEG_COS = -COS_DEG[1:]  # ascending


def degree_bins(cos: np.ndarray) -> np.ndarray:
    """The whole degrees of the angles of cosine ``cos``: ``k`` for angles in ``[k, k + 1)``."""
    return np.minimum(np.searchsorted(_NEG_COS, -cos, side="right"), 179)


def mode_share(cos: np.ndarray) -> float:
    """Share of angles (given by their cosines) in the :data:`MODES` commonest 1-degree bins.

    Planned shapes repeat a few angles (a cylinder's segments, 45 and 90 degree bevels); a
    decimator's angles spread over the whole range.
    """
    if len(cos) == 0:
        return math.nan
    counts = np.bincount(degree_bins(cos), minlength=180)
    return float(np.sort(counts)[-MODES:].sum() / len(cos))


def _nan_measures() -> dict:
    return dict.fromkeys(MEASURE_NAMES, math.nan)


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Unnormalized face normals (F, 3): exact integers in float64 for quantized input."""
    a = v[f[:, 0]]
    u = v[f[:, 1]] - a
    w = v[f[:, 2]] - a
    n = np.empty_like(u)
    n[:, 0] = u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1]
    n[:, 1] = u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2]
    n[:, 2] = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    return n


def dihedral_measures(v: np.ndarray, f: np.ndarray) -> dict:
    """Coplanar, split-quad, crease, smooth and concave shares over the interior edges.

    Coplanarity is exact: on the integer grid the fourth vertex's offset from the first face's
    plane is an integer, zero or not, so the measure does not depend on a tolerance.
    """
    nf = len(f)
    f1, f2, j1, j2 = interior_pairs(f, len(v))
    out = {}
    npairs = len(f1)
    if npairs == 0:
        return {
            "coplanar_pair_share": math.nan,
            "quad_pair_share": 0.0,
            "crease_share": math.nan,
            "smooth_share": math.nan,
            "concave_share": math.nan,
            "dihedral_mode_share": math.nan,
        }
    n = _normals(v, f)
    norm = np.sqrt((n * n).sum(axis=1))
    a = f[f1, j1]
    b = f[f1, (j1 + 1) % 3]
    d1 = f[f1, (j1 + 2) % 3]  # the corner of f1 off the shared edge
    d2 = f[f2, (j2 + 2) % 3]
    n1 = n[f1]
    side = ((v[d2] - v[a]) * n1).sum(axis=1)  # d2 against f1's plane (exact integer)
    coplanar = side == 0
    # a convex quad: the other diagonal d1-d2 separates a from b inside the plane
    e = v[d2] - v[d1]
    ca = _cross(e, v[a] - v[d1])
    cb = _cross(e, v[b] - v[d1])
    convex = coplanar & ((ca * cb).sum(axis=1) < 0)
    in_quad = np.zeros(nf, dtype=bool)
    in_quad[f1[convex]] = True
    in_quad[f2[convex]] = True
    # with consistent orientation the edge runs a -> b in f1 and b -> a in f2
    oriented = f[f2, j2] == b
    good = (norm[f1] > 0) & (norm[f2] > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (n1 * n[f2]).sum(axis=1) / (norm[f1] * norm[f2])
    cos = np.where(oriented, cos, -cos)[good]  # of the dihedral angle: 1 is flat
    out["coplanar_pair_share"] = float(coplanar.mean())
    out["quad_pair_share"] = float(in_quad.mean())
    lo, hi = COS_DEG[int(SMOOTH_LO)], COS_DEG[int(CREASE)]
    if len(cos):
        out["crease_share"] = float((cos < hi).mean())
        out["smooth_share"] = float(((cos <= lo) & (cos >= hi)).mean())
    else:
        out["crease_share"] = out["smooth_share"] = math.nan
    # concave: d2 on the front of f1's (outward) normal; only oriented pairs say which side
    bent = oriented & good & ~coplanar
    out["dihedral_mode_share"] = mode_share(cos[cos <= lo])
    out["concave_share"] = float((side[bent] > 0).mean()) if bent.any() else math.nan
    return out


def _cross(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.stack(
        [
            u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1],
            u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2],
            u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0],
        ],
        axis=1,
    )


def triangle_measures(v: np.ndarray, f: np.ndarray) -> dict:
    """Right-angle, sliver and axis-aligned-normal shares of the faces."""
    p = v[f]  # (F, 3, 3)
    e = p[:, [1, 2, 0]] - p  # edge j runs from corner j to j + 1
    ln = np.sqrt((e * e).sum(axis=2))
    # the corner j is between edge j and the reversed edge j - 1
    dots = -(e * e[:, [2, 0, 1]]).sum(axis=2)
    lens = ln * ln[:, [2, 0, 1]]
    ok = (lens > 0).all(axis=1)
    cos = dots[ok] / lens[ok]  # of each corner's angle
    c_lo, c_hi = COS_DEG[90 - int(RIGHT_TOL)], COS_DEG[90 + int(RIGHT_TOL)]
    n = _normals(v, f)
    zero = (n == 0).sum(axis=1)
    area = (n != 0).any(axis=1)
    if not len(cos):
        return {
            "right_angle_share": math.nan,
            "sliver_share": math.nan,
            "corner_mode_share": math.nan,
            "axis_normal_share": 0.0,
        }
    return {
        "corner_mode_share": mode_share(cos.reshape(-1)),
        "right_angle_share": float(((cos > c_hi) & (cos < c_lo)).any(axis=1).mean()),
        "sliver_share": float((cos > COS_DEG[int(SLIVER)]).any(axis=1).mean()),
        "axis_normal_share": float((area & (zero == 2)).sum() / max(int(area.sum()), 1)),
    }


def mirror_share(qv: np.ndarray) -> float:
    """The largest share, over the three axes, of vertices whose mirror image is a vertex.

    The mirror plane is the bounding box's mid-plane; on the integer grid the image of ``x`` is
    ``min + max - x`` exactly, so a mesh built by mirroring scores 1 and a decimated scan, whose
    vertices sit wherever the decimator left them, only by chance.
    """
    v = np.asarray(qv, dtype=np.int64)
    if len(v) == 0:
        return math.nan
    span = 1 << 16  # coordinates are below 2**15 (int16)
    key = np.unique((v[:, 0] * span + v[:, 1]) * span + v[:, 2])
    best = 0.0
    for axis in range(3):
        m = v.copy()
        m[:, axis] = v[:, axis].min() + v[:, axis].max() - v[:, axis]
        mk = (m[:, 0] * span + m[:, 1]) * span + m[:, 2]
        pos = np.minimum(np.searchsorted(key, mk), len(key) - 1)
        best = max(best, float((key[pos] == mk).mean()))
    return best


def ring_share(qv: np.ndarray) -> float:
    """The largest share, over the three axes, of vertices on a crowded coordinate plane.

    A plane ``x = L`` is crowded when at least :data:`RING_MIN` vertices lie on it and more than
    a third of those within ``RING_HALF`` levels either side: the rings of a cylinder, a
    modular grid. A decimator leaves coordinates whose histogram varies smoothly.
    """
    v = np.asarray(qv, dtype=np.int64)
    if len(v) == 0:
        return math.nan
    best = 0.0
    w = 2 * RING_HALF + 1
    for axis in range(3):
        c = v[:, axis] - v[:, axis].min()
        h = np.bincount(c)
        cs = np.concatenate(([0], np.cumsum(np.pad(h, RING_HALF))))
        window = cs[w:] - cs[:-w]  # the sum of h over L - RING_HALF .. L + RING_HALF
        crowded = (h >= RING_MIN) & (3 * h > window)
        best = max(best, float(h[crowded].sum() / len(v)))
    return best


def valence_regular_share(f: np.ndarray, num_vertices: int) -> float:
    """Share of interior vertices with 5, 6 or 7 neighbours (what decimators leave)."""
    edges, counts = unique_edges(f, max(num_vertices, 1))
    val = np.bincount(edges.reshape(-1), minlength=num_vertices)
    boundary = np.zeros(num_vertices, dtype=bool)
    boundary[edges[counts != 2].reshape(-1)] = True
    inner = ~boundary & (val > 0)
    if not inner.any():
        return math.nan
    vi = val[inner]
    return float(((vi >= 5) & (vi <= 7)).mean())


def measure_quality_numpy(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """:data:`MEASURE_NAMES` for one quantized mesh with numpy (the reference)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0 or len(v) == 0:
        return _nan_measures()
    out = dihedral_measures(v, f)
    out.update(triangle_measures(v, f))
    out["mirror_share"] = mirror_share(vertices)
    out["ring_share"] = ring_share(vertices)
    out["valence_regular_share"] = valence_regular_share(f, len(v))
    out.update(topology_measures(vertices, faces))
    out.update(local_measures(vertices, faces))
    return out


def measure_quality(vertices: np.ndarray, faces: np.ndarray, impl: str = "auto") -> dict:
    """:data:`MEASURE_NAMES` for one quantized mesh; ``impl="auto"`` in C where built (the
    same values bit for bit; :data:`TOPOLOGY_NAMES` and :data:`LOCAL_NAMES` with numpy either
    way), ``"numpy"`` with
    :func:`measure_quality_numpy`."""
    if impl == "auto" and _quality is not None:
        out = _quality.quality(
            np.ascontiguousarray(vertices, dtype=np.int16),
            np.ascontiguousarray(faces, dtype=np.int32),
            COS_DEG,
            SMOOTH_LO,
            CREASE,
            RIGHT_TOL,
            SLIVER,
            MODES,
            RING_MIN,
            RING_HALF,
        )
        if out is not None:
            out.update(topology_measures(vertices, faces))
            out.update(local_measures(vertices, faces))
            return out
    return measure_quality_numpy(vertices, faces)
