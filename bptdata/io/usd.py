"""USD, USDA, USDC and USDZ through Pixar's usd-core (``pip install 'bptdata[usd]'``).

Before the stage is composed, every layer it would open (sublayers, references, payloads, in
every variant) is listed from the layers themselves, one at a time, and each must lie inside
the input root (or inside the USDZ package): a file that names one outside, a URL or an
expression is refused (``unsafe_reference``), and nothing outside is opened. Every mesh prim of
the composed stage (instance proxies and point-instancer prototypes included) is placed with
its world transform; the stage's ``upAxis`` and ``metersPerUnit`` are then converted to glTF's
convention (Y up, metres). A subdivision surface is kept as its control cage (the points and
faces as stored); ``holeIndices`` faces are left out; ``leftHanded`` meshes are turned round.
"""

from __future__ import annotations

import os

import numpy as np

from .open import inside
from .polygons import fan_triangles
from .scene import LoadError, RawMesh, join_instances

#: layers one file may pull in (a reference graph bigger than this is refused)
MAX_LAYERS = 1000


def _gf(m) -> np.ndarray:
    """A Gf.Matrix4d (row vectors: ``p' = p M``) as a (4, 4) column-vector matrix."""
    return np.array(m, dtype=np.float64).reshape(4, 4).T


def _check_layers(path: str, root: str) -> None:
    """Open the layers ``path`` depends on, one at a time, refusing any outside ``root``."""
    from pxr import Sdf

    package = path.lower().endswith(".usdz")
    seen, todo = set(), [path]
    while todo:
        at = todo.pop()
        if at in seen:
            continue
        seen.add(at)
        if len(seen) > MAX_LAYERS:
            raise LoadError(path, "too_large_file", f"more than {MAX_LAYERS} layers referenced")
        layer = Sdf.Layer.FindOrOpen(at)
        if layer is None:
            raise LoadError(path, "load_error", f"cannot read layer {os.path.basename(at)}")
        for dep in layer.GetCompositionAssetDependencies():
            if not dep:  # an internal reference (a prim of the same layer)
                continue
            bad = "`" in dep or "${" in dep or "://" in dep or dep.startswith(("file:", "@"))
            if bad:
                detail = f"refused reference {dep!r}: not a file name"
                raise LoadError(path, "unsafe_reference", detail)
            resolved = layer.ComputeAbsolutePath(dep)
            if package and "[" in resolved and resolved.startswith(path + "["):
                todo.append(resolved)  # a layer inside this package
                continue
            real = os.path.realpath(resolved)
            if not inside(real, root):
                detail = f"refused reference {dep!r}: outside the input folder"
                raise LoadError(path, "unsafe_reference", detail)
            if not os.path.isfile(real):
                raise LoadError(path, "load_error", f"referenced layer {dep!r} not found")
            todo.append(real)
        clips = []  # value clips open their layers when a value is read: refused outright

        def visit(spec_path, layer=layer, clips=clips):
            if spec_path.IsPrimPath() and not clips:
                spec = layer.GetPrimAtPath(spec_path)
                if spec and (spec.HasInfo("clips") or spec.HasInfo("clipAssetPaths")):
                    clips.append(str(spec_path))

        layer.Traverse(Sdf.Path.absoluteRootPath, visit)
        if clips:
            detail = f"prim {clips[0]} reads value clips (other layers; not opened)"
            raise LoadError(path, "unsafe_reference", detail)


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray] | None:
    """Points (V, 3) and triangles (F, 3) of a UsdGeom.Mesh, or None when it has none."""
    from pxr import UsdGeom

    points = mesh.GetPointsAttr().Get()
    counts = mesh.GetFaceVertexCountsAttr().Get()
    index = mesh.GetFaceVertexIndicesAttr().Get()
    if points is None or counts is None or index is None or len(points) == 0:
        return None
    verts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(counts, dtype=np.int64)
    index = np.asarray(index, dtype=np.int64)
    holes = mesh.GetHoleIndicesAttr().Get()
    keep = np.ones(len(counts), dtype=bool)
    if holes is not None and len(holes):
        holes = np.asarray(holes, dtype=np.int64)
        keep[holes[(holes >= 0) & (holes < len(counts))]] = False
    try:
        faces = fan_triangles(counts, index)
    except ValueError as exc:
        raise LoadError("", "load_error", f"mesh {mesh.GetPath()}: {exc}") from None
    if not keep.all():
        faces = faces[np.repeat(keep, np.maximum(counts - 2, 0))]
    if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
        faces = faces[:, ::-1]
    return verts, faces


def load_usd(path: str, root: str, max_faces: int | None = None) -> RawMesh:
    """The mesh prims of the USD stage at ``path``, placed, in metres with Y up, and joined.

    Parameters
    ----------
    path : str
        A ``.usd``, ``.usda``, ``.usdc`` or ``.usdz`` file.
    root : str
        The folder nothing outside of which is opened (the input root; the file's folder).
    max_faces : int, optional
        More triangles than this over the placed meshes is ``too_many_faces``.

    Returns
    -------
    RawMesh
        Vertices (V, 3) and triangles (F, 3).

    Raises
    ------
    LoadError
        ``unsafe_reference``, ``load_error``, ``too_many_faces``, ``too_large_file``;
        ImportError when usd-core is not installed.
    """
    from pxr import Tf, Usd, UsdGeom

    path = os.path.realpath(path)
    root = os.path.realpath(root)
    try:
        _check_layers(path, root)
        stage = Usd.Stage.Open(path, Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        detail = " ".join(str(exc).split())[:300]
        raise LoadError(path, "load_error", f"usd: {detail}") from None
    if stage is None:
        raise LoadError(path, "load_error", "usd-core could not open the stage")
    cache = UsdGeom.XformCache(Usd.TimeCode.Default())
    placed, total = [], 0
    mesh_cache: dict = {}

    def add(mesh_prim, matrix: np.ndarray) -> None:
        nonlocal total
        key = mesh_prim.GetPath()
        if key not in mesh_cache:
            mesh_cache[key] = _mesh_arrays(UsdGeom.Mesh(mesh_prim))
        got = mesh_cache[key]
        if got is None:
            return
        total += len(got[1])
        if max_faces is not None and total > max_faces:
            raise LoadError(path, "too_many_faces", f"the stage places {total} faces > {max_faces}")
        placed.append((matrix, *got))

    instancers = []
    it = iter(stage.Traverse(Usd.TraverseInstanceProxies()))
    for prim in it:
        if prim.IsA(UsdGeom.PointInstancer):
            instancers.append(prim)
            it.PruneChildren()  # its prototypes are placed by it, not where they stand
        elif prim.IsA(UsdGeom.Mesh):
            if UsdGeom.Imageable(prim).ComputeVisibility() != UsdGeom.Tokens.invisible:
                add(prim, _gf(cache.GetLocalToWorldTransform(prim)))
    for prim in instancers:
        _place_instances(UsdGeom.PointInstancer(prim), cache, add)
    up = UsdGeom.GetStageUpAxis(stage)
    scale = UsdGeom.GetStageMetersPerUnit(stage)
    to_gltf = np.eye(4) * scale
    to_gltf[3, 3] = 1.0
    if up == UsdGeom.Tokens.z:  # (x, y, z) Z up -> (x, z, -y) Y up, as Blender's glTF export
        to_gltf = to_gltf @ np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]])
    placed = [(to_gltf @ m, v, f) for m, v, f in placed]
    return join_instances(placed)


def _place_instances(instancer, cache, add) -> None:
    """Each prototype's meshes at each instance of a UsdGeom.PointInstancer."""
    from pxr import Usd, UsdGeom

    stage = instancer.GetPrim().GetStage()
    protos = [stage.GetPrimAtPath(p) for p in instancer.GetPrototypesRel().GetTargets()]
    ids = instancer.GetProtoIndicesAttr().Get()
    if not protos or ids is None:
        return
    now = Usd.TimeCode.Default()
    xforms = instancer.ComputeInstanceTransformsAtTime(now, now)
    world = _gf(cache.GetLocalToWorldTransform(instancer.GetPrim()))
    for proto_id, xform in zip(ids, xforms):
        if not 0 <= proto_id < len(protos) or not protos[proto_id]:
            continue
        proto = protos[proto_id]
        here = world @ _gf(xform)
        for prim in Usd.PrimRange(proto, Usd.TraverseInstanceProxies()):
            if prim.IsA(UsdGeom.Mesh):
                # the prototype's own transform and those below it, then the instance's
                rel = _gf(cache.ComputeRelativeTransform(prim, proto.GetParent())[0])
                add(prim, here @ rel)
