"""Header prechecks: a truncated file or one that declares more faces than allowed is refused
before trimesh parses it (STL, PLY, OFF, OBJ, glTF/GLB)."""

from __future__ import annotations

import io
import json
import os

from .scene import LoadError

try:
    from .. import _mesh  # the C fast path of the glTF header's face count
except ImportError:  # built without a C compiler: json.loads does it
    _mesh = None


def _ply_faces(head: bytes) -> int | None:
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return None
    for line in head[:end].splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"face":
            return int(parts[2])
    return 0


def _off_faces(head: bytes) -> int | None:
    lines = [ln.split(b"#")[0].strip() for ln in head.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0].upper().endswith(b"OFF"):
        return None
    rest = lines[0][3:].split() if len(lines[0]) > 3 else []
    counts = rest or (lines[1].split() if len(lines) > 1 else [])
    return int(counts[1]) if len(counts) >= 2 else None


def _gltf_faces(doc: dict) -> int:
    """Triangles a glTF document instantiates (meshes times the nodes that place them)."""
    accessors = doc.get("accessors", [])
    per_mesh = []
    for mesh in doc.get("meshes", []):
        n = 0
        for prim in mesh.get("primitives", []):
            idx = prim.get("indices")
            acc = idx if idx is not None else prim.get("attributes", {}).get("POSITION")
            if isinstance(acc, int) and 0 <= acc < len(accessors):
                n += int(accessors[acc].get("count", 0)) // 3
        per_mesh.append(n)
    nodes = doc.get("nodes", [])
    total, visits = 0, 0
    stack = [n for s in doc.get("scenes", []) for n in s.get("nodes", [])]
    if not stack:
        stack = list(range(len(nodes)))
    while stack:
        i = stack.pop()
        visits += 1
        if visits > 1_000_000 or not isinstance(i, int) or not 0 <= i < len(nodes):
            return 1 << 62  # a node graph this big (or broken) is refused
        node = nodes[i]
        m = node.get("mesh")
        if isinstance(m, int) and 0 <= m < len(per_mesh):
            total += per_mesh[m]
        stack.extend(node.get("children", []))
    return total


def _gltf_doc(text: bytes) -> dict:
    """The parts of a glTF JSON header :func:`_gltf_faces` reads.

    In C where built (``bptdata._mesh.gltf_index``: it builds only those parts, a quarter of
    ``json.loads``'s cost on the artist corpus, and declines what the two could read
    differently), else, or when declined, the whole document with ``json.loads``.
    """
    if _mesh is not None:
        doc = _mesh.gltf_index(text)
        if doc is not None:
            return doc
    return json.loads(text)


def _open(path: str, data: bytes | None):
    """The file, or its bytes already read, as a binary file object."""
    return open(path, "rb") if data is None else io.BytesIO(data)


def precheck_faces(path: str | os.PathLike, data: bytes | None = None) -> int | None:
    """Triangles a file declares, read from its header without parsing the geometry.

    Covers binary STL, PLY, OFF, OBJ (``f`` lines; polygons count once), GLB and glTF. Returns
    None when the format is not covered or the header cannot be read (the loader decides).
    ``data``: the file's bytes when the caller has read them already (the file is not opened).
    A glTF node graph is walked path by path, so a cycle or a DAG of many paths counts as
    huge: refused before trimesh sees it (its loader would stop at an iteration limit, or
    spend a long time on it).
    """
    import struct

    path = os.fspath(path)
    name = path.lower()
    size = os.path.getsize(path) if data is None else len(data)
    try:
        with _open(path, data) as fh:
            if name.endswith(".obj"):  # count "f " lines in bounded chunks
                n, tail = 0, b"\n"
                while chunk := fh.read(1 << 24):
                    data = tail + chunk
                    n += data.count(b"\nf ")
                    tail = data[-2:]  # a match across the boundary starts in these 2 bytes
                return n
            head = fh.read(65536)
            if name.endswith(".stl"):
                if len(head) >= 84 and not head[:5].lower() == b"solid":
                    n = struct.unpack("<I", head[80:84])[0]
                    return n if 84 + 50 * n == size else None
                return None
            if name.endswith(".ply"):
                return _ply_faces(head)
            if name.endswith(".off"):
                return _off_faces(head)
            if name.endswith(".gltf"):
                fh.seek(0)
                return _gltf_faces(_gltf_doc(fh.read()))
            if name.endswith(".glb"):
                if len(head) < 20 or head[:4] != b"glTF":
                    return None
                length = struct.unpack("<I", head[12:16])[0]
                fh.seek(20)
                return _gltf_faces(_gltf_doc(fh.read(length)))
    except (OSError, ValueError, struct.error, AttributeError, TypeError):
        return None
    return None


def _check_truncated(path: str, data: bytes | None = None) -> None:
    """``truncated_file`` when a binary header declares more bytes than the file holds."""
    import struct

    name = path.lower()
    if not name.endswith((".glb", ".stl")):
        return
    size = os.path.getsize(path) if data is None else len(data)
    with _open(path, data) as fh:
        head = fh.read(84)
    if name.endswith(".glb") and len(head) >= 12 and head[:4] == b"glTF":
        declared = struct.unpack("<I", head[8:12])[0]
        if declared > size:
            raise LoadError(
                path, "truncated_file", f"header declares {declared} bytes, file has {size}"
            )
    if name.endswith(".stl") and len(head) == 84 and head[:5].lower() != b"solid":
        n = struct.unpack("<I", head[80:84])[0]
        if 84 + 50 * n > size:
            raise LoadError(
                path,
                "truncated_file",
                f"header declares {n} triangles ({84 + 50 * n} bytes), file has {size}",
            )


def precheck(
    path: str | os.PathLike, max_faces: int | None = None, data: bytes | None = None
) -> None:
    """Header checks before any parsing: ``truncated_file``, ``too_many_faces`` (LoadError).

    ``data``: the file's bytes when the caller has read them already (the file is not opened).
    """
    path = os.fspath(path)
    _check_truncated(path, data)
    if max_faces is not None:
        declared = precheck_faces(path, data)
        if declared is not None and declared > max_faces:
            raise LoadError(path, "too_many_faces", f"header declares {declared} > {max_faces}")
