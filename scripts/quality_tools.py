"""The reduction tools scripts/quality_data.py makes its negatives with, as the world reduces
scans: quadric decimation (fast-simplification; MeshLab with its default options and with
planar quadric, boundary and normal preservation and optimal placement), vertex clustering,
isotropic remeshing, screened Poisson reconstruction, voxel resampling, mirrored halves.

Each tool is ``(vertices, faces, target, rng) -> (vertices, faces)``, about ``target`` faces;
:data:`TOOLS` names them. Dev-only (pymeshlab, fast-simplification).
"""

from __future__ import annotations

import numpy as np


def _ms(v, f):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(v, np.float64), np.asarray(f, np.int32)))
    return ms


def _out(ms):
    m = ms.current_mesh()
    return m.vertex_matrix(), m.face_matrix()


def fs_quadric(v, f, target, rng):
    """fast-simplification's quadric decimation."""
    import fast_simplification

    if target >= len(f):
        return v, f
    return fast_simplification.simplify(
        np.asarray(v, np.float32), np.asarray(f, np.int32), target_reduction=1 - target / len(f)
    )


def ml_quadric(v, f, target, rng, **opts):
    """MeshLab's quadric edge collapse, its default options unless ``opts``."""
    ms = _ms(v, f)
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target), **opts)
    return _out(ms)


def ml_quadric_opts(v, f, target, rng):
    """MeshLab's quadric edge collapse with planar quadric, boundary and normal preservation
    and optimal placement each drawn at random (at least one off its default)."""
    while True:
        o = {k: bool(rng.integers(2)) for k in ("planarquadric", "preserveboundary")}
        o.update(preservenormal=bool(rng.integers(2)), optimalplacement=bool(rng.integers(2)))
        if o["planarquadric"] or o["preserveboundary"] or o["preservenormal"]:
            break
        if not o["optimalplacement"]:
            break
    return ml_quadric(v, f, target, rng, **o)


def _search(make, target, x):
    """The output of ``make(x)`` (a cell size: faces fall as its square grows) with about
    ``target`` faces: three secant steps on faces ~ x ** -2 from the first guess ``x``."""
    best = None
    for _ in range(3):
        v, f = make(x)
        if best is None or abs(len(f) - target) < abs(len(best[1]) - target):
            best = (v, f)
        if abs(len(f) - target) < 0.15 * target:
            break
        x *= float(np.sqrt(max(len(f), 1) / target))
    return best


def clustering(v, f, target, rng):
    """MeshLab's vertex clustering, its cell size searched for the target."""
    import pymeshlab

    def make(pct):
        ms = _ms(v, f)
        ms.meshing_decimation_clustering(threshold=pymeshlab.PercentageValue(pct))
        return _out(ms)

    return _search(make, target, 100 * _edge_for(v, f, target) / _diag(v))


def _edge_for(v, f, target):
    """The equilateral edge length that tiles the mesh's area with ``target`` triangles."""
    p = np.asarray(v, np.float64)[np.asarray(f, np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    return float(np.sqrt(4 * area / (np.sqrt(3) * target)))


def _diag(v):
    v = np.asarray(v, np.float64)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def isotropic(v, f, target, rng):
    """MeshLab's isotropic explicit remeshing at the edge length that gives about ``target``."""
    import pymeshlab

    ms = _ms(v, f)
    length = _edge_for(v, f, target)
    ms.meshing_isotropic_explicit_remeshing(
        iterations=int(rng.integers(3, 6)), targetlen=pymeshlab.PureValue(length)
    )
    return _out(ms)


def poisson(v, f, target, rng):
    """Screened Poisson reconstruction from the vertices and their normals, then quadric
    decimation to the target where it made more (a reconstructed scan as shipped)."""
    ms = _ms(v, f)
    ms.compute_normal_per_vertex()
    ms.generate_surface_reconstruction_screened_poisson(
        depth=int(rng.integers(5, 7 if target < 2000 else 8)), threads=1, preclean=True
    )
    pv, pf = _out(ms)
    return fs_quadric(pv, pf, target, rng)


def voxel_mc(v, f, target, rng):
    """MeshLab's uniform resampling (a distance field's marching cubes), the cell size searched
    for about twice the target, then quadric decimation to it half the time."""
    import pymeshlab

    def make(pct):
        ms = _ms(v, f)
        ms.generate_resampled_uniform_mesh(cellsize=pymeshlab.PercentageValue(pct))
        return _out(ms)

    aim = 2 * target if rng.integers(2) else target
    mv, mf = _search(make, aim, 100 * _edge_for(v, f, aim) / _diag(v))
    return fs_quadric(mv, mf, target, rng) if len(mf) > target else (mv, mf)


def mirrored(v, f, target, rng):
    """A quadric decimation's half left of the bounding box's mid-plane and its mirror image,
    welded on the plane: a sculpt made with symmetry on, a symmetrized scan."""
    dv, df = fs_quadric(v, f, target, rng)
    d = np.asarray(dv, np.float64).copy()
    g = np.asarray(df, np.int64)
    m = (d[:, 0].min() + d[:, 0].max()) / 2
    g = g[d[g, 0].mean(axis=1) <= m]
    d[:, 0] = np.minimum(d[:, 0], m)
    w = d.copy()
    w[:, 0] = 2 * m - w[:, 0]
    uniq, inv = np.unique(np.concatenate([d, w]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    h = np.concatenate([inv[g], inv[g[:, ::-1] + len(d)]])
    h = h[(h[:, 0] != h[:, 1]) & (h[:, 1] != h[:, 2]) & (h[:, 0] != h[:, 2])]
    return uniq, h


#: every tool by name
TOOLS = dict(
    fs_quadric=fs_quadric,
    ml_quadric=ml_quadric,
    ml_quadric_opts=ml_quadric_opts,
    clustering=clustering,
    isotropic=isotropic,
    poisson=poisson,
    voxel_mc=voxel_mc,
    mirrored=mirrored,
)
