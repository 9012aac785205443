"""PLY faces that trimesh skips: triangle strips (``element tristrips``, as Cyberware and
Stanford scans store them, one row or one row per strip) and polygon elements under other
names. A small parser of its own (ASCII and binary, either byte order): trimesh's reads list
rows of one length only outside the ``face`` element."""

from __future__ import annotations

import numpy as np

from .polygons import fan_triangles, strip_triangles

#: names of a list property that holds vertex indices, as exporters write them
_INDEX_NAMES = ("vertex_indices", "vertex_index")
_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _header(data: bytes) -> tuple[str, list, int]:
    """The format, the elements ``(name, count, properties)`` and where the body starts.

    A property is ``(name, dtype)`` or ``(name, count dtype, item dtype)`` for a list.
    """
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file (no ply ... end_header)")
    body = data.index(b"\n", end) + 1
    fmt, elements = "", []
    for line in data[:end].decode("ascii", "replace").splitlines()[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements:
            if parts[1] == "list":
                elements[-1][2].append((parts[4], _TYPES[parts[2]], _TYPES[parts[3]]))
            else:
                elements[-1][2].append((parts[2], _TYPES[parts[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"PLY format {fmt!r} is not read")
    return fmt, elements, body


def _read(data: bytes) -> dict[str, dict[str, object]]:
    """Every element's properties: scalars as arrays, lists as lists of arrays."""
    fmt, elements, pos = _header(data)
    out: dict[str, dict[str, object]] = {}
    if fmt == "ascii":
        tokens = data[pos:].split()
        at = 0
        for name, count, props in elements:
            if all(len(p) == 2 for p in props):  # fixed width: one reshape
                k = len(props)
                block = np.array(tokens[at : at + count * k], dtype=np.float64)
                if len(block) != count * k:
                    raise ValueError(f"PLY element {name} is cut short")
                at += count * k
                block = block.reshape(count, k)
                out[name] = {p[0]: block[:, i].astype(p[1]) for i, p in enumerate(props)}
                continue
            cols: dict[str, list] = {p[0]: [] for p in props}
            for _ in range(count):
                for p in props:
                    if len(p) == 2:
                        cols[p[0]].append(float(tokens[at]))
                        at += 1
                    else:
                        n = int(tokens[at])
                        cols[p[0]].append(np.array(tokens[at + 1 : at + 1 + n], dtype=np.int64))
                        at += 1 + n
            out[name] = cols
        return out
    end = "<" if fmt == "binary_little_endian" else ">"
    for name, count, props in elements:
        if all(len(p) == 2 for p in props):
            dtype = np.dtype([(p[0], end + p[1]) for p in props])
            block = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
            pos += count * dtype.itemsize
            out[name] = {p[0]: block[p[0]] for p in props}
            continue
        cols = {p[0]: [] for p in props}
        for _ in range(count):
            for p in props:
                if len(p) == 2:
                    item = np.dtype(end + p[1])
                    cols[p[0]].append(np.frombuffer(data, item, 1, pos)[0])
                    pos += item.itemsize
                else:
                    size, item = np.dtype(end + p[1]), np.dtype(end + p[2])
                    n = int(np.frombuffer(data, size, 1, pos)[0])
                    pos += size.itemsize
                    cols[p[0]].append(np.frombuffer(data, item, n, pos).astype(np.int64))
                    pos += n * item.itemsize
        out[name] = cols
    return out


def ply_extra_faces(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices (V, 3) and triangles (F, 3) of a PLY whose faces trimesh does not read.

    Triangle strips (an element whose name holds ``strip``, each row one or more strips
    joined by ``-1``) become triangles with the strips' alternating winding
    (:func:`~bptdata.io.polygons.strip_triangles`); another element than ``face`` holding
    ``vertex_indices`` is read as polygons (fans). None when the file has no such element.

    Raises
    ------
    ValueError
        The file is not a PLY this parser reads, or is cut short.
    """
    elements = _read(data)
    vertex = elements.get("vertex")
    if not vertex or not all(k in vertex for k in "xyz"):
        return None
    tris = []
    for name, cols in elements.items():
        rows = next((cols[p] for p in _INDEX_NAMES if p in cols), None)
        if name in ("vertex", "face") or rows is None or not len(rows):
            continue
        if "strip" in name:
            joined = np.concatenate([np.append(r, -1) for r in rows]).astype(np.int64)
            tris.append(strip_triangles(joined))
        else:
            counts = np.array([len(r) for r in rows], dtype=np.int64)
            tris.append(fan_triangles(counts, np.concatenate(rows)))
    if not tris:
        return None
    verts = np.column_stack([np.asarray(vertex[k], dtype=np.float64) for k in "xyz"])
    return verts, np.concatenate(tris)
