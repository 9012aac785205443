"""PLY faces that trimesh skips: triangle strips (``element tristrips``, as Cyberware and
Stanford scans store them) and polygon elements under other names, read with trimesh's own
PLY parser so that the vertices are the ones trimesh reads."""

from __future__ import annotations

import io

import numpy as np

from .polygons import fan_triangles, strip_triangles

#: names of a list property that holds vertex indices, as exporters write them
_INDEX_NAMES = ("vertex_indices", "vertex_index")


def _rows(data, name: str) -> list[np.ndarray] | None:
    """The rows of the list property ``name`` of a parsed PLY element, or None.

    trimesh stores an element as a structured array (``f0`` the count, ``f1`` the values) or
    as a dict of arrays (2-D when every row has one length, else one array per row).
    """
    if isinstance(data, dict):
        col = data.get(name)
    elif isinstance(data, np.ndarray) and data.dtype.names and name in data.dtype.names:
        col = data[name]
        if col.dtype.names and "f1" in col.dtype.names:
            col = col["f1"]
    else:
        return None
    if col is None:
        return None
    if isinstance(col, np.ndarray) and col.dtype != object:
        return list(np.atleast_2d(col))
    return [np.asarray(r).ravel() for r in col]


def ply_extra_faces(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices (V, 3) and triangles (F, 3) of a PLY whose faces trimesh does not read.

    Triangle strips (an element named ``tristrips``, each row one or more strips joined by
    ``-1``) become triangles with the strips' alternating winding
    (:func:`~bptdata.io.polygons.strip_triangles`); another element than ``face`` holding
    ``vertex_indices`` is read as polygons (fans). None when the file has no such element.

    Raises
    ------
    ValueError
        The file is not a PLY trimesh's parser reads.
    """
    from trimesh.exchange import ply

    fh = io.BytesIO(data)
    elements, is_ascii, _ = ply._parse_header(fh)
    (ply._ply_ascii if is_ascii else ply._ply_binary)(elements, fh)
    vertex = elements.get("vertex")
    if not vertex or not vertex["length"]:
        return None
    tris = []
    for name, element in elements.items():
        if name in ("vertex", "face") or not element["length"]:
            continue
        rows = next((r for p in _INDEX_NAMES if (r := _rows(element["data"], p))), None)
        if rows is None:
            continue
        if "strip" in name:
            joined = np.concatenate([np.append(r, -1) for r in rows]).astype(np.int64)
            tris.append(strip_triangles(joined))
        else:
            counts = np.array([len(r) for r in rows], dtype=np.int64)
            tris.append(fan_triangles(counts, np.concatenate(rows)))
    if not tris:
        return None
    verts = np.column_stack([np.asarray(vertex["data"][k]).ravel() for k in "xyz"])
    return verts.astype(np.float64), np.concatenate(tris)
