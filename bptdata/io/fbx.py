"""FBX (binary and ASCII, 6.x and 7.x) through ufbx (``pip install 'bptdata[fbx]'``).

ufbx parses the file from its bytes (nothing else is opened: external files are not loaded)
and converts the scene to glTF's convention, right-handed Y up in metres, whatever axes and
unit the file declares. Every mesh is placed at each node that instances it with that node's
``geometry_to_world`` (its world transform with the FBX geometric transform and pivots), and
the meshes joined as a glTF scene's are (:func:`~bptdata.io.scene.join_instances`).
"""

from __future__ import annotations

import itertools

import numpy as np

from .polygons import fan_triangles
from .scene import LoadError, RawMesh, join_instances

#: ufbx errors that say the file is cut short ("empty": cut right after its header)
_TRUNCATED = ("TruncatedFileError", "TruncatedVertexStreamError", "EmptyFileError")


#: a rotation entry this close to 0 or to +-1 (relative to its column's scale) is that value
ROTATION_SNAP = 1e-6


def snap_rotation(matrix: np.ndarray) -> np.ndarray:
    """``matrix`` (4, 4) with the entries of its rotation that lie within
    :data:`ROTATION_SNAP` of 0 or +-1 (per column, scale divided out) set to them.

    FBX stores node rotations as Euler angles in degrees, written from a float32 rotation, so
    a writer's quarter turn (its axis conversion above all) reads back as -90.0000025 degrees,
    a cosine of 4e-8 instead of 0. Far below the quantization step, that still moves vertices
    that lie on a step's boundary (the centre plane of a symmetric model) to the other side,
    and one asset saved as GLB and as FBX would tokenize differently. Only FBX is snapped:
    glTF, USD and Blender store matrices or quaternions that read back as written (and the
    reference outputs were made without it).
    """
    m = np.array(matrix, dtype=np.float64)
    scale = np.linalg.norm(m[:3, :3], axis=0)
    if not (scale > 0).all():
        return m
    r = m[:3, :3] / scale
    r = np.where(np.abs(r) < ROTATION_SNAP, 0.0, r)
    r = np.where(np.abs(np.abs(r) - 1.0) < ROTATION_SNAP, np.sign(r), r)
    # the scale as written (1, 100), not the norm of a noisy column (0.9999999999999998)
    scale = np.array([float(f"{x:.12g}") for x in scale])
    m[:3, :3] = r * scale
    return m


def _matrix(m) -> np.ndarray:
    """A ufbx affine matrix (columns ``c0..c3``) as a (4, 4) array."""
    out = np.eye(4)
    out[:3, :] = np.array([tuple(m.c0), tuple(m.c1), tuple(m.c2), tuple(m.c3)]).T
    return out


def load_fbx(path: str, data: bytes, max_faces: int | None = None) -> RawMesh:
    """The meshes of the FBX file ``data`` (named ``path``), placed and joined.

    Parameters
    ----------
    path : str
        The file's name, for errors.
    data : bytes
        The file's bytes.
    max_faces : int, optional
        More triangles than this over every instance is ``too_many_faces`` (counted before
        the arrays are built).

    Returns
    -------
    RawMesh
        Vertices (V, 3) in metres, Y up, and triangles (F, 3): polygons as fans.

    Raises
    ------
    LoadError
        ``truncated_file``, ``load_error`` (ufbx refused the file), ``too_many_faces``;
        ImportError when ufbx is not installed.
    """
    import ufbx

    try:
        scene = ufbx.load_memory(
            data,
            target_axes=ufbx.axes_right_handed_y_up,
            target_unit_meters=1.0,
            load_external_files=False,
            ignore_animation=True,
            ignore_embedded=True,
            filename=path,
        )
    except ufbx.UfbxError as exc:
        reason = "truncated_file" if type(exc).__name__ in _TRUNCATED else "load_error"
        raise LoadError(path, reason, f"ufbx: {type(exc).__name__}: {exc}") from None
    meshes = [m for m in scene.meshes if len(m.instances)]
    if max_faces is not None:
        total = sum(m.num_triangles * len(m.instances) for m in meshes)
        if total > max_faces:
            raise LoadError(path, "too_many_faces", f"the scene places {total} faces > {max_faces}")
    placed = []
    for mesh in meshes:
        n = mesh.num_vertices
        verts = np.fromiter(
            itertools.chain.from_iterable(mesh.vertices), dtype=np.float64, count=3 * n
        ).reshape(-1, 3)
        index = np.fromiter(mesh.vertex_indices, dtype=np.int64, count=mesh.num_indices)
        spans = np.fromiter(
            itertools.chain.from_iterable(mesh.faces), dtype=np.int64, count=2 * mesh.num_faces
        ).reshape(-1, 2)  # (first index, count) per polygon
        counts = spans[:, 1]
        # ufbx gives polygons in order, each starting where the previous ended
        if len(spans) and not np.array_equal(spans[:, 0], np.cumsum(counts) - counts):
            order = np.concatenate([np.arange(b, b + c) for b, c in spans])
            index = index[order]
        else:
            index = index[: counts.sum()]
        faces = fan_triangles(counts, index)
        for node in mesh.instances:
            placed.append((snap_rotation(_matrix(node.geometry_to_world)), verts, faces))
    try:
        return join_instances(placed)
    except LoadError as exc:
        raise LoadError(path, exc.reason, exc.detail) from None
