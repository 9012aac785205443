"""Load a mesh file with trimesh into plain (vertices, faces) arrays.

Scenes are flattened with their node transforms, as ``trimesh.load(path, force='mesh',
process=False)`` does in the reference: every instance gets its own transformed copy of the
geometry's vertices, and a transform that mirrors flips the winding of its faces.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh import transformations

_IDENTITY4 = np.eye(4)
_IDENTITY3 = np.eye(3)


class LoadError(Exception):
    """A file could not be read as a triangle mesh; ``reason`` is a short code."""

    def __init__(self, path: str | os.PathLike, reason: str, detail: str):
        self.path = os.fspath(path)
        self.reason = reason
        self.detail = detail
        super().__init__(f"{self.path}: {reason}: {detail}")


@dataclass(frozen=True)
class RawMesh:
    """A mesh as loaded: float vertices (V, 3) and int64 triangle faces (F, 3)."""

    vertices: np.ndarray
    faces: np.ndarray


def scene_to_arrays(scene: trimesh.Scene) -> RawMesh:
    """Concatenate every triangle-mesh instance of ``scene`` with its world transform.

    Matches ``Scene.to_mesh()`` of trimesh 5.2 vertex for vertex, without copying
    visuals or building intermediate Trimesh objects.
    """
    verts, faces = [], []
    offset = 0
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geom = scene.geometry.get(name)
        if not isinstance(geom, trimesh.Trimesh):
            continue
        v = np.asarray(geom.vertices, dtype=np.float64)
        f = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
        matrix = np.asarray(transform, dtype=np.float64)
        if not trimesh.util.allclose(matrix, _IDENTITY4, 1e-8):
            v = transformations.transform_points(v, matrix=matrix)
            rotates = not trimesh.util.allclose(matrix[:3, :3], _IDENTITY3, atol=1e-6)
            if rotates and transformations.flips_winding(matrix):
                f = f[:, ::-1]
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    if not verts:
        return RawMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    return RawMesh(np.concatenate(verts), np.concatenate(faces))


def load_mesh(path: str | os.PathLike, resolver=None) -> RawMesh:
    """Load ``path`` as one triangle mesh (scene flattened, no processing).

    Parameters
    ----------
    path : path-like
        Any file trimesh reads (OBJ, GLB, glTF, PLY, STL, OFF, ...).
    resolver : trimesh resolver, optional
        Where referenced files (glTF buffers, OBJ materials) are looked up.

    Raises
    ------
    LoadError
        ``load_error`` when trimesh fails; ``no_faces`` when nothing triangular is in it.
    """
    path = os.fspath(path)
    try:
        scene = trimesh.load_scene(path, resolver=resolver, process=False)
    except Exception as exc:  # trimesh raises many types on bad input
        raise LoadError(path, "load_error", f"{type(exc).__name__}: {exc}") from exc
    raw = scene_to_arrays(scene)
    if len(raw.faces) == 0:
        raise LoadError(path, "no_faces", "the file holds no triangle faces")
    return raw
