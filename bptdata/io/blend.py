"""Blender files through Blender's own Python module (``pip install 'bptdata[blend]'``).

The file is opened with its scripts disabled (a .blend can carry Python that runs on load),
after a scan of its blocks: one that links other .blend files (a library block) is refused
before Blender opens it, so nothing outside the file is read. Every visible mesh object of the
file's scene is evaluated (its modifiers applied, as Blender's glTF exporter does), placed
with its world matrix, converted from Blender's Z up to glTF's Y up, and joined.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from .scene import LoadError, RawMesh, join_instances

#: Blender's Z up to glTF's Y up: (x, y, z) -> (x, z, -y), as its glTF exporter writes
Z_UP_TO_Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]])
#: bytes a .blend may unpack to from its zstd or gzip compression before it is refused
MAX_UNPACKED = 4 << 30


def _unpacked(data: bytes) -> bytes:
    """The .blend's bytes, decompressed (zstd since Blender 3.0, gzip before)."""
    if data[:4] == b"\x28\xb5\x2f\xfd":
        import zstandard

        parts, size = [], 0
        with zstandard.ZstdDecompressor().stream_reader(data) as fh:
            while size <= MAX_UNPACKED and (part := fh.read(1 << 24)):  # reads return pieces
                parts.append(part)
                size += len(part)
        out = b"".join(parts)
    elif data[:2] == b"\x1f\x8b":
        import gzip
        import io

        with gzip.GzipFile(fileobj=io.BytesIO(data)) as fh:
            out = fh.read(MAX_UNPACKED + 1)
    else:
        return data
    if len(out) > MAX_UNPACKED:
        raise LoadError("", "too_large_file", f"the file unpacks to more than {MAX_UNPACKED} bytes")
    return out


def block_codes(data: bytes) -> set[bytes]:
    """The codes of the blocks of a .blend file (``OB``, ``ME``, ``LI``, ...).

    Reads both headers: ``BLENDER-v300`` (12 bytes; 4- or 8-byte pointers, either byte order)
    and Blender 5's ``BLENDER17-01v0500`` (its blocks with 64-bit lengths).

    Raises
    ------
    LoadError
        ``load_error`` when the file is not a .blend; ``truncated_file`` when a block runs past
        the end.
    """
    raw = _unpacked(data)
    if not raw.startswith(b"BLENDER"):
        raise LoadError("", "load_error", "not a Blender file (no BLENDER header)")
    if raw[7:9].isdigit():  # BLENDER17-01v0500: header size, format version, endian, version
        size = int(raw[7:9])
        end = "<" if raw[12:13] == b"v" else ">"
        # code, SDNA index, old address, length, count
        fmt, pos = end + "4siQqq", size
    else:
        pointer = 8 if raw[7:8] == b"-" else 4
        end = "<" if raw[8:9] == b"v" else ">"
        fmt, pos = end + "4si" + ("Q" if pointer == 8 else "I") + "ii", 12
    head = struct.calcsize(fmt)
    codes = set()
    while pos + head <= len(raw):
        fields = struct.unpack_from(fmt, raw, pos)
        code = fields[0]
        length = fields[3] if raw[7:9].isdigit() else fields[1]
        codes.add(code.rstrip(b"\0"))
        if code == b"ENDB":
            return codes
        if length < 0 or pos + head + length > len(raw):
            raise LoadError("", "truncated_file", f"block {code!r} runs past the end of the file")
        pos += head + length
    raise LoadError("", "truncated_file", "the file ends before its ENDB block")


@contextmanager
def _quiet() -> Iterator[None]:
    """Blender's own prints (its NumPy 1.x build's warning at import, "Read blend: ..." per
    file) kept off this process's stdout and stderr (descriptors 1 and 2)."""
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def load_blend(path: str, data: bytes, max_faces: int | None = None) -> RawMesh:
    """The evaluated meshes of the .blend at ``path`` (``data`` its bytes), placed and joined.

    Returns
    -------
    RawMesh
        Vertices (V, 3) Y up, in Blender units (metres), and triangles (F, 3): Blender's
        triangulation of each polygon (its loop triangles).

    Raises
    ------
    LoadError
        ``unsafe_reference`` (the file links library files), ``load_error``,
        ``truncated_file``, ``too_many_faces``; ImportError when bpy is not installed.
    """
    try:
        codes = block_codes(data)
    except LoadError as exc:
        raise LoadError(path, exc.reason, exc.detail) from None
    if b"LI" in codes:
        raise LoadError(path, "unsafe_reference", "links library .blend files (not opened)")
    with _quiet():
        import bpy

        try:
            bpy.ops.wm.open_mainfile(filepath=path, load_ui=False, use_scripts=False)
        except RuntimeError as exc:
            detail = f"bpy: {' '.join(str(exc).split())[:300]}"
            raise LoadError(path, "load_error", detail) from None
    to_gltf = Z_UP_TO_Y_UP.copy()
    to_gltf[:3] *= bpy.context.scene.unit_settings.scale_length or 1.0  # metres per unit
    depsgraph = bpy.context.evaluated_depsgraph_get()
    placed, total = [], 0
    for inst in depsgraph.object_instances:  # objects and their instances (collections, ...)
        obj = inst.object
        if obj.type != "MESH":
            continue
        mesh = obj.to_mesh()  # evaluated: modifiers applied
        try:
            mesh.calc_loop_triangles()
            n_v, n_t = len(mesh.vertices), len(mesh.loop_triangles)
            total += n_t
            if max_faces is not None and total > max_faces:
                detail = f"the scene places {total} faces > {max_faces}"
                raise LoadError(path, "too_many_faces", detail)
            verts = np.zeros(3 * n_v, dtype=np.float32)
            mesh.vertices.foreach_get("co", verts)
            faces = np.zeros(3 * n_t, dtype=np.int32)
            mesh.loop_triangles.foreach_get("vertices", faces)
        finally:
            obj.to_mesh_clear()
        world = np.array(inst.matrix_world, dtype=np.float64).reshape(4, 4)
        placed.append((to_gltf @ world, verts.reshape(-1, 3), faces.reshape(-1, 3)))
    return join_instances(placed)
