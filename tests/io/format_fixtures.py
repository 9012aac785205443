"""One asset written in several formats by writers other than bptdata's readers: Blender
(``bpy``: GLB, FBX in two axis/unit settings, OBJ, .blend) and usd-core (USDZ, Z up in
centimetres, shared meshes as instanceable references). Used by the round-trip tests and
``bench/bench_formats.py``; everything is written into a folder the caller gives (tmp)."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np

#: the formats :func:`blender_export` writes, each into its own subfolder
BLENDER_FORMATS = ("glb", "fbx", "fbx_zcm", "obj", "blend")

# Run in a fresh interpreter (bpy is a whole Blender: it does not share a process well).
# argv: out folder, "dup" or "", then the GLB files. "dup" adds a linked duplicate of the
# first mesh object (one mesh data, two objects: an instance in FBX, glTF and .blend) moved
# and turned, so the formats' instancing is exercised.
_BLENDER = r"""
import math, os, sys
import bpy, mathutils
out, dup, files = sys.argv[1], sys.argv[2] == "dup", sys.argv[3:]
for src in files:
    name = os.path.splitext(os.path.basename(src))[0]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=src)
    if dup:
        first = next(o for o in bpy.data.objects if o.type == "MESH")
        twin = first.copy()  # shares first.data
        bpy.context.scene.collection.objects.link(twin)
        twin.parent = first.parent
        twin.matrix_basis = first.matrix_basis.copy()
        twin.location.x += 2 * max(first.dimensions)
        twin.rotation_euler.z += math.radians(90)
    def path(fmt, ext):
        os.makedirs(os.path.join(out, fmt), exist_ok=True)
        return os.path.join(out, fmt, name + "." + ext)
    bpy.ops.export_scene.gltf(filepath=path("glb", "glb"), export_format="GLB")
    bpy.ops.export_scene.fbx(filepath=path("fbx", "fbx"))
    bpy.ops.wm.obj_export(filepath=path("obj", "obj"), export_materials=False)
    bpy.ops.wm.save_as_mainfile(filepath=path("blend", "blend"), compress=True)
    # Z up in centimetres: the file's axes and unit scale say so, the reader converts back;
    # the scene is scaled up as its unit shrinks, so that it is the same size in metres
    bpy.context.scene.unit_settings.scale_length = 0.01
    for o in bpy.data.objects:
        if o.parent is None:
            o.matrix_basis = mathutils.Matrix.Scale(100, 4) @ o.matrix_basis
    bpy.ops.export_scene.fbx(
        filepath=path("fbx_zcm", "fbx"), axis_up="Z", axis_forward="Y",
        apply_unit_scale=True, apply_scale_options="FBX_SCALE_UNITS",
    )
"""


def have_bpy() -> bool:
    """Whether Blender's Python module imports in a fresh interpreter."""
    code = "import bpy"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    return run.returncode == 0


def blender_export(glbs: list[str], out: str | os.PathLike, dup: bool = False) -> Path:
    """Write each GLB of ``glbs`` again with Blender as ``out/{glb,fbx,fbx_zcm,obj,blend}/``.

    ``fbx`` is Blender's FBX default (Y up, metres); ``fbx_zcm`` declares Z up and
    centimetres. ``dup``: each scene gets a moved and turned linked duplicate of its first mesh.
    """
    out = Path(out)
    args = [sys.executable, "-c", _BLENDER, str(out), "dup" if dup else "", *map(str, glbs)]
    subprocess.run(args, check=True, capture_output=True, timeout=1800)
    return out


def folder_tokens(folder: str | os.PathLike, out: str | os.PathLike) -> dict[str, list[int]]:
    """Ingest ``folder`` into ``out/meshes``, tokenize it into ``out/train``: the tokens of
    each kept row by its source's name without the extension."""
    from bptdata.dataset import iter_records
    from bptdata.ingest import ingest
    from bptdata.tokenize import tokenize_dataset

    out = Path(out)
    ingest([str(folder)], out / "meshes")
    tokenize_dataset(out / "meshes", out / "train", max_len=0, num_points=64)
    rows = iter_records(out / "train")
    return {os.path.splitext(r["source"])[0]: list(r["tokens"]) for r in rows}


def write_obj(glb: str | os.PathLike, out: str | os.PathLike) -> Path:
    """The scene of ``glb`` flattened and written as OBJ by trimesh's exporter with 17
    decimals (Blender's OBJ has 6: its rounding alone moves vertices across a quantization
    boundary)."""
    import trimesh
    from trimesh.exchange.obj import export_obj

    from bptdata.io.load import load_mesh

    raw = load_mesh(glb)
    mesh = trimesh.Trimesh(raw.vertices, raw.faces, process=False)
    out = Path(out)
    out.write_text(export_obj(mesh, include_normals=False, include_texture=False, digits=17))
    return out


def write_usdz(glb: str | os.PathLike, out: str | os.PathLike) -> Path:
    """The scene of ``glb`` (read with trimesh) written as a USDZ with usd-core's writer.

    The stage says Z up and centimetres (its root prim turns and scales the Y-up metre scene);
    each node is an Xform with its transform; a mesh placed by several nodes is one prim under
    ``/Prototypes``, referenced by instanceable prims.
    """
    import trimesh
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdUtils, Vt

    scene = trimesh.load_scene(str(glb), process=False)
    out = Path(out)
    usdc = out.with_suffix(".usdc")
    stage = Usd.Stage.CreateNew(str(usdc))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    # Y-up metres -> Z-up centimetres: (x, y, z) -> 100 (x, -z, y)
    to_z = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]]) * 100
    to_z[3, 3] = 1
    world.AddTransformOp().Set(Gf.Matrix4d(to_z.T.tolist()))
    uses: dict[str, int] = {}
    for node in scene.graph.nodes_geometry:
        name = scene.graph[node][1]
        uses[name] = uses.get(name, 0) + 1
    protos = {}
    for k, (name, geom) in enumerate(sorted(scene.geometry.items())):
        if not isinstance(geom, trimesh.Trimesh):
            continue
        path = f"/Prototypes/m{k}" if uses.get(name, 0) > 1 else None
        protos[name] = (path, geom)
        if path:  # the instances share what is below the prototype, not the prim itself
            UsdGeom.Xform.Define(stage, path)
            _mesh(stage, path + "/mesh", geom, UsdGeom, Vt)
    stage.OverridePrim("/Prototypes").SetSpecifier(Sdf.SpecifierClass)
    for k, node in enumerate(scene.graph.nodes_geometry):
        matrix, name = scene.graph[node]
        if name not in protos:
            continue
        xf = UsdGeom.Xform.Define(stage, f"/World/n{k}")
        xf.AddTransformOp().Set(Gf.Matrix4d(np.asarray(matrix, dtype=np.float64).T.tolist()))
        proto, geom = protos[name]
        if proto:
            inst = stage.DefinePrim(f"/World/n{k}/geo")
            inst.GetReferences().AddInternalReference(proto)
            inst.SetInstanceable(True)
        else:
            _mesh(stage, f"/World/n{k}/geo", geom, UsdGeom, Vt)
    stage.GetRootLayer().Save()
    UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(usdc)), str(out))
    usdc.unlink()
    return out


def _mesh(stage, path: str, geom, UsdGeom, Vt) -> None:
    mesh = UsdGeom.Mesh.Define(stage, path)
    v = np.asarray(geom.vertices, dtype=np.float32)
    f = np.asarray(geom.faces, dtype=np.int32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.ravel()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)


def binary_fbx(
    vertices: np.ndarray, polygon_index: list[int], count: int | None = None, zlib: bool = False
) -> bytes:
    """A binary FBX 7.4 file: one mesh (``polygon_index`` as FBX writes it, the last index of
    each polygon as ``-1 - i``) placed by one model. ``count``: the element count its
    vertex array declares (a lie when given); ``zlib``: that array deflated."""
    import zlib as zl

    def prop(value) -> bytes:
        if isinstance(value, str):
            raw = value.encode()
            return b"S" + struct.pack("<I", len(raw)) + raw
        if isinstance(value, int):
            return b"L" + struct.pack("<q", value)
        code, arr = value  # an array: (code, numpy array)
        data = arr.tobytes()
        n = len(arr) if code != "d" or count is None else count
        if zlib and code == "d":
            data = zl.compress(data)
            return code.encode() + struct.pack("<III", n, 1, len(data)) + data
        return code.encode() + struct.pack("<III", n, 0, len(data)) + data

    def node(name: str, props: list, children: list, at: int) -> bytes:
        plist = b"".join(prop(p) for p in props)
        head_len = 13 + len(name)
        body, pos = b"", at + head_len + len(plist)
        for child in children:
            part = child(pos)
            body += part
            pos += len(part)
        if children:
            body += b"\0" * 13
        end = at + head_len + len(plist) + len(body)
        head = struct.pack("<IIIB", end, len(props), len(plist), len(name)) + name.encode()
        return head + plist + body

    def n(name, props, children=()):
        return lambda at: node(name, props, list(children), at)

    verts = np.asarray(vertices, dtype="<f8").ravel()
    index = np.asarray(polygon_index, dtype="<i4")
    top = [
        n("FBXHeaderExtension", [], [n("FBXVersion", [7400])]),
        n(
            "Objects",
            [],
            [
                n(
                    "Geometry",
                    [100, "quad\x00\x01Geometry", "Mesh"],
                    [n("Vertices", [("d", verts)]), n("PolygonVertexIndex", [("i", index)])],
                ),
                n("Model", [200, "a\x00\x01Model", "Mesh"], [n("Version", [232])]),
            ],
        ),
        n("Connections", [], [n("C", ["OO", 100, 200]), n("C", ["OO", 200, 0])]),
    ]
    out = b"Kaydara FBX Binary  \x00\x1a\x00" + struct.pack("<I", 7400)
    for t in top:
        out += t(len(out))
    return out + b"\0" * 13 + b"\0" * 160
