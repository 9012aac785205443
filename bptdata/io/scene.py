"""What a load returns and how a scene becomes one mesh: :class:`LoadError`, :class:`RawMesh`,
:func:`scene_to_arrays` (node transforms applied, as ``trimesh.load(path, force='mesh')``), and
the guard that keeps trimesh's ids unique while bptdata loads a file."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh import transformations

# trimesh up to 5.2.4 names the frames of a glTF mesh's extra primitives with a random
# 6-hex-digit id (``util.unique_id``, 24 bits of ``random``) and never checks it: when two ids
# of one file repeat, one primitive's frame replaces the other's and its geometry is lost (seen
# once in a test run, on a 14-primitive corpus file). While bptdata loads a file, ids are drawn
# again until new; the patch is in place only during bptdata's own loads.
_LOADING = threading.local()
_trimesh_unique_id = trimesh.util.unique_id
_PATCH_LOCK = threading.Lock()
_patch_users = 0


def _unique_id(length: int = 12) -> str:
    """``trimesh.util.unique_id``, never repeating within one :func:`load_mesh` call."""
    uid = _trimesh_unique_id(length)
    seen = getattr(_LOADING, "ids", None)
    if seen is not None:
        while uid in seen:
            uid = _trimesh_unique_id(length)
        seen.add(uid)
    return uid


@contextmanager
def fresh_ids() -> Iterator[None]:
    """Within the block, this thread's trimesh ids never repeat; trimesh's own function is
    restored when the last thread inside leaves (other threads see ids as trimesh draws them)."""
    global _patch_users
    with _PATCH_LOCK:
        if _patch_users == 0:
            trimesh.util.unique_id = _unique_id
        _patch_users += 1
    _LOADING.ids = set()
    try:
        yield
    finally:
        _LOADING.ids = None
        with _PATCH_LOCK:
            _patch_users -= 1
            if _patch_users == 0:
                trimesh.util.unique_id = _trimesh_unique_id


_IDENTITY4 = np.eye(4)
#: formats trimesh unpacks (zip, bz2, tar.gz, tar.bz2): read from the path, not from bytes
ARCHIVES = frozenset(trimesh.exchange.load.compressed_loaders)
_IDENTITY3 = np.eye(3)


class LoadError(Exception):
    """A file could not be read as a triangle mesh; ``reason`` is a short code.

    ``member``: the archive member the error is about (its detail names it), if any.
    """

    def __init__(self, path: str | os.PathLike, reason: str, detail: str, member=None):
        self.path = os.fspath(path)
        self.reason = reason
        self.detail = detail
        self.member = member
        super().__init__(f"{self.path}: {reason}: {detail}")


#: the extra that installs what a format needs, by extension (trimesh names the package)
EXTRAS = {
    "dae": "collada",
    "zae": "collada",
    "fbx": "fbx",
    "usd": "usd",
    "usda": "usd",
    "usdc": "usd",
    "usdz": "usd",
    "blend": "blend",
}

#: install lines that are not a plain extra: bpy 5.0.1, the last release for Python 3.11,
#: declares numpy<2 (bptdata is built on NumPy 2) and works with it through the buffer
#: interface bptdata uses, so it goes in without its dependencies
HINTS = {"blend": "pip install 'bptdata[blend]' && pip install --no-deps bpy==5.0.1"}


def missing_package(path: str | os.PathLike, detail: str, member=None) -> LoadError:
    """``missing_package``: the format needs an optional package that is not installed. A
    re-run retries such files, so the detail says to install it and run again."""
    ext = file_type(member or os.fspath(path))
    extra = EXTRAS.get(ext)
    how = HINTS.get(extra) or (f"pip install 'bptdata[{extra}]'" if extra else "install it")
    detail = f"{detail} ({how}, then run the same command again: it retries these files)"
    return LoadError(path, "missing_package", detail, member)


@dataclass(frozen=True)
class RawMesh:
    """A mesh as loaded: float vertices (V, 3) and int64 triangle faces (F, 3), and what the
    file says of how it was made: ``mesh_nodes``, the mesh instances its scene placed, and
    ``materials``, the distinct materials they use (0: none named, or a loader that does not
    read them). A modeller's file often has several of each; a scan, one or none."""

    vertices: np.ndarray
    faces: np.ndarray
    mesh_nodes: int = 0
    materials: int = 0


def scene_to_arrays(scene: trimesh.Scene, max_faces: int | None = None) -> RawMesh:
    """Concatenate every triangle-mesh instance of ``scene`` with its world transform.

    Matches ``Scene.to_mesh()`` of trimesh 5.2 vertex for vertex, without copying
    visuals or building intermediate Trimesh objects. ``max_faces``: the instances are counted
    first, and more faces than this raise ``too_many_faces`` (:class:`LoadError`, path empty)
    before any copy is made (a small file can place one mesh many times).
    """
    instances = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geom = scene.geometry.get(name)
        if isinstance(geom, trimesh.Trimesh):
            instances.append((transform, geom))
    placed = [(np.asarray(t, dtype=np.float64), g.vertices, g.faces) for t, g in instances]
    return join_instances(placed, max_faces, count_materials(g for _, g in instances))


def count_materials(geometries) -> int:
    """Distinct materials of trimesh geometries (by name, else by object): 0 when none has one."""
    seen = set()
    for g in geometries:
        m = getattr(getattr(g, "visual", None), "material", None)
        if m is not None:
            seen.add(getattr(m, "name", None) or id(m))
    return len(seen)


def join_instances(instances: list, max_faces: int | None = None, materials: int = 0) -> RawMesh:
    """One mesh of ``(transform (4, 4), vertices (V, 3), faces (F, 3))`` instances, each placed
    by its transform as trimesh places a scene's (a mirroring one reverses the winding).

    The one way every loader (trimesh scenes, FBX, USD, Blender) joins what it read, so that
    one asset read from any format gets the same arrays. ``max_faces``: counted before any
    copy (``too_many_faces``, path empty). ``materials``: the instances' distinct materials
    (:class:`RawMesh`); ``mesh_nodes`` is the number of instances.
    """
    if max_faces is not None:
        total = sum(len(faces) for _, _, faces in instances)
        if total > max_faces:
            raise LoadError("", "too_many_faces", f"the scene places {total} faces > {max_faces}")
    verts, faces = [], []
    offset = 0
    for matrix, v, f in instances:
        v = np.asarray(v, dtype=np.float64)
        f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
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
    return RawMesh(np.concatenate(verts), np.concatenate(faces), len(verts), materials)


def file_type(path: str | os.PathLike) -> str:
    """The format trimesh reads ``path`` as: its extension, lower case (``tar.gz`` whole)."""
    return trimesh.util.split_extension(os.fspath(path), special=["tar.gz", "tar.bz2"]).lower()
