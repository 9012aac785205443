"""FBX, USD, Blender and PLY-strip loading: conventions converted, instancing and transforms
applied, one asset in several formats giving the same tokens, hostile files rejected."""

from __future__ import annotations

import os
import struct
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bptdata.io.load import LoadError, load_mesh_safe
from bptdata.io.polygons import fan_triangles, strip_triangles
from bptdata.io.scene import missing_package

from ..conftest import CORPUS, need_shared
from .format_fixtures import binary_fbx, blender_export, folder_tokens, have_bpy, write_usdz

ufbx = pytest.importorskip("ufbx")
pxr = pytest.importorskip("pxr")
HAVE_BPY = have_bpy()
needs_bpy = pytest.mark.skipif(not HAVE_BPY, reason="bpy (bptdata[blend]) is not installed")


def _faces(path) -> tuple[np.ndarray, np.ndarray]:
    raw, refused = load_mesh_safe(path)
    assert refused == []
    return raw.vertices, raw.faces


# --- polygons and PLY strips ------------------------------------------------------------


def test_fan_triangles_polygons_and_points():
    counts = [3, 4, 2, 5]
    index = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
    got = fan_triangles(counts, index).tolist()
    assert got == [[0, 1, 2], [3, 4, 5], [3, 5, 6], [9, 10, 11], [9, 11, 12], [9, 12, 13]]
    with pytest.raises(ValueError):
        fan_triangles([3, 3], [0, 1, 2])


def test_strip_triangles_alternate_and_restart():
    got = strip_triangles([0, 1, 2, 3, 4, -1, 5, 6, 7, -1, 8, 9, -1, 1, 1, 2, 3])
    # odd triangles swap their first two vertices; a 2-vertex strip gives none; a repeated
    # vertex (a strip join) gives a degenerate triangle, left out, the parity kept
    assert got.tolist() == [[0, 1, 2], [2, 1, 3], [2, 3, 4], [5, 6, 7], [2, 1, 3]]


def _strips(rng, n_vertices: int) -> list[list[int]]:
    strips = []
    for length in (3, 4, 5, 8, 11):  # odd and even strip lengths
        strips.append(list(rng.choice(n_vertices, size=length, replace=False)))
    return strips


def _write_ply(path: Path, verts: np.ndarray, element: str, rows: list[list[int]], binary: bool):
    fmt = "binary_little_endian" if binary else "ascii"
    head = (
        f"ply\nformat {fmt} 1.0\nelement vertex {len(verts)}\nproperty float x\n"
        f"property float y\nproperty float z\nelement {element} {len(rows)}\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(head.encode())
        if binary:
            fh.write(verts.astype("<f4").tobytes())
            for r in rows:
                fh.write(struct.pack("<B", len(r)) + np.asarray(r, "<i4").tobytes())
        else:
            fh.write("".join(" ".join(map(str, v)) + "\n" for v in verts).encode())
            fh.write("".join(" ".join(map(str, [len(r), *r])) + "\n" for r in rows).encode())


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("one_row", [True, False])
def test_ply_tristrips_match_indexed_twin(tmp_path, binary, one_row):
    rng = np.random.default_rng(3)
    verts = rng.random((40, 3)).astype(np.float32)
    strips = _strips(rng, len(verts))
    tris = []
    for s in strips:  # the reference decoding, one triangle at a time
        for i in range(len(s) - 2):
            a, b, c = s[i : i + 3]
            tris.append([b, a, c] if i % 2 else [a, b, c])
    # one row with -1 restarts (as Cyberware scans store them), or one row per strip
    rows = [sum(([*s, -1] for s in strips), [])[:-1]] if one_row else strips
    _write_ply(tmp_path / "strips.ply", verts, "tristrips", rows, binary)
    _write_ply(tmp_path / "faces.ply", verts, "face", tris, binary)
    v1, f1 = _faces(tmp_path / "strips.ply")
    v2, f2 = _faces(tmp_path / "faces.ply")
    assert len(f1) == sum(len(s) - 2 for s in strips)
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_array_equal(f1, f2)


# --- FBX ---------------------------------------------------------------------------------

FBX7 = """\
; FBX 7.4.0 project file
FBXHeaderExtension:  {
    FBXHeaderVersion: 1003
    FBXVersion: 7400
}
GlobalSettings:  {
    Version: 1000
    Properties70:  {
        P: "UpAxis", "int", "Integer", "",2
        P: "UpAxisSign", "int", "Integer", "",1
        P: "FrontAxis", "int", "Integer", "",1
        P: "FrontAxisSign", "int", "Integer", "",-1
        P: "CoordAxis", "int", "Integer", "",0
        P: "CoordAxisSign", "int", "Integer", "",1
        P: "UnitScaleFactor", "double", "Number", "",%(unit)s
    }
}
Objects:  {
    Geometry: 100, "Geometry::quad", "Mesh" {
        Vertices: *12 {
            a: 0,0,0,1,0,0,1,2,0,0,2,3
        }
        PolygonVertexIndex: *4 {
            a: 0,1,2,-4
        }
    }
    Model: 200, "Model::a", "Mesh" {
        Version: 232
        Properties70:  {
            P: "Lcl Translation", "Lcl Translation", "", "A",5,0,0
        }
    }
    Model: 201, "Model::b", "Mesh" {
        Version: 232
        Properties70:  {
            P: "Lcl Translation", "Lcl Translation", "", "A",0,7,0
            P: "GeometricTranslation", "Vector3D", "Vector", "",0,0,1
        }
    }
}
Connections:  {
    C: "OO",100,200
    C: "OO",100,201
    C: "OO",200,0
    C: "OO",201,0
}
"""

FBX6 = """\
; FBX 6.1.0 project file
FBXHeaderExtension:  {
    FBXHeaderVersion: 1003
    FBXVersion: 6100
}
Objects:  {
    Model: "Model::a", "Mesh" {
        Version: 232
        Properties60:  {
            Property: "Lcl Translation", "Lcl Translation", "A",5,0,0
        }
        Vertices: 0,0,0,1,0,0,1,2,0,0,2,3
        PolygonVertexIndex: 0,1,2,-4
    }
}
Connections:  {
    Connect: "OO", "Model::a", "Model::Scene"
}
"""


def test_fbx7_ascii_z_up_instances_geometric_transform(tmp_path):
    # Z up, 1 unit = 100 cm: one quad placed by two models, one with a geometric translation
    (tmp_path / "q.fbx").write_text(FBX7 % {"unit": 100})
    v, f = _faces(tmp_path / "q.fbx")
    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 3.0]])
    a = quad + [5, 0, 0]
    b = quad + [0, 7, 1]
    want = np.concatenate([a, b])[:, [0, 2, 1]] * [1, 1, -1]  # Z up -> Y up: (x, z, -y)
    np.testing.assert_allclose(v, want, atol=1e-9)
    assert f.tolist() == [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]
    (tmp_path / "cm.fbx").write_text(FBX7 % {"unit": 1})  # centimetres
    v_cm, _ = _faces(tmp_path / "cm.fbx")
    np.testing.assert_allclose(v_cm, want / 100, atol=1e-9)


def test_fbx_float32_quarter_turn_reads_as_exact(tmp_path):
    # a writer's -90 degrees from a float32 rotation: cos = 4e-8, snapped to 0, so vertices on
    # a quantization step's boundary stay where the GLB has them
    turned = FBX7.replace(
        '"A",5,0,0',
        '"A",5,0,0\n            P: "Lcl Rotation", "Lcl Rotation", "", "A",-90.0000025,0,0',
    )
    (tmp_path / "t.fbx").write_text(turned % {"unit": 100})
    v, _ = _faces(tmp_path / "t.fbx")
    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 3.0]])
    a = quad[:, [0, 2, 1]] * [1, 1, -1] + [5, 0, 0]  # -90 about X: (x, y, z) -> (x, z, -y)
    np.testing.assert_array_equal(v[:4], a[:, [0, 2, 1]] * [1, 1, -1])


def test_fbx6_ascii_centimetres_by_default(tmp_path):
    (tmp_path / "q6.fbx").write_text(FBX6)
    v, f = _faces(tmp_path / "q6.fbx")
    want = (np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 3.0]]) + [5, 0, 0]) / 100
    np.testing.assert_allclose(v, want, atol=1e-9)
    assert f.tolist() == [[0, 1, 2], [0, 2, 3]]


# --- USD ---------------------------------------------------------------------------------

USDA_QUAD = """\
#usda 1.0
(
    upAxis = "%(up)s"
    metersPerUnit = %(mpu)s
)
def Xform "W" (%(meta)s)
{
    double3 xformOp:translate = (5, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
    def Mesh "quad"
    {
        point3f[] points = [(0,0,0), (1,0,0), (1,2,0), (0,2,3), (9,9,9)]
        int[] faceVertexCounts = [4, 3]
        int[] faceVertexIndices = [0, 1, 2, 3, 0, 1, 4]
        int[] holeIndices = [1]
        uniform token subdivisionScheme = "catmullClark"
    }
}
"""


def test_usda_up_axis_units_holes_and_control_cage(tmp_path):
    p = tmp_path / "q.usda"
    p.write_text(USDA_QUAD % {"up": "Z", "mpu": 0.01, "meta": ""})
    v, f = _faces(p)
    quad = (np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 3], [9, 9, 9.0]]) + [5, 0, 0]) * 0.01
    np.testing.assert_allclose(v, quad[:, [0, 2, 1]] * [1, 1, -1], atol=1e-9)
    # the subdivision surface is its cage (2 triangles of the quad); the hole face is left out
    assert f.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_usd_references_inside_and_instances(tmp_path):
    (tmp_path / "part.usda").write_text(USDA_QUAD % {"up": "Y", "mpu": 1, "meta": ""})
    (tmp_path / "scene.usda").write_text(
        textwrap.dedent("""\
        #usda 1.0
        (
            metersPerUnit = 1
        )
        def Xform "A" (instanceable = true
            references = @./part.usda@</W>) { }
        def Xform "B" (instanceable = true
            references = @./part.usda@</W>)
        {
            double3 xformOp:translate = (0, 10, 0)
            uniform token[] xformOpOrder = ["xformOp:translate"]
        }
        """)
    )
    v, f = _faces(tmp_path / "scene.usda")
    assert len(f) == 4  # the quad at each instance
    assert sorted(np.unique(v[f.ravel(), 1].round(6))) == [0, 2, 10, 12]


def test_usdz_from_usd_core_writer_matches_glb(tmp_path):
    need_shared()
    glb = CORPUS / "artist" / "kenney-platformer-kit" / "arrows.glb"  # one mesh placed twice
    usdz = write_usdz(glb, tmp_path / "arrows.usdz")
    v1, f1 = _faces(glb)
    v2, f2 = _faces(usdz)
    np.testing.assert_allclose(v1, v2, atol=1e-6)
    np.testing.assert_array_equal(f1, f2)


# --- hostile FBX and USD: rejects with reasons, nothing outside the root opened -----------


def _reject(path) -> LoadError:
    with pytest.raises(LoadError) as info:
        load_mesh_safe(path)
    return info.value


def test_usd_reference_outside_root_is_never_opened(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    os.mkfifo(tmp_path / "outside.usda")  # opening it would block: the test would hang
    for i, ref in enumerate(["../outside.usda", str(tmp_path / "outside.usda")]):
        for arc in ("references", "payload"):
            p = root / f"r{i}{arc}.usda"
            p.write_text(f'#usda 1.0\ndef Xform "A" ({arc} = @{ref}@) {{ }}\n')
            exc = _reject(p)
            assert exc.reason == "unsafe_reference", exc
            assert "outside" in exc.detail
    p = root / "sub.usda"
    p.write_text("#usda 1.0\n(\n    subLayers = [@../outside.usda@]\n)\n")
    assert _reject(p).reason == "unsafe_reference"
    p = root / "url.usda"
    p.write_text('#usda 1.0\ndef Xform "A" (references = @http://example.com/x.usda@) { }\n')
    assert _reject(p).reason == "unsafe_reference"
    p = root / "clips.usda"
    p.write_text(
        '#usda 1.0\ndef Mesh "A" (clips = { dictionary default = '
        "{ asset[] assetPaths = [@../outside.usda@] } }) { }\n"
    )
    assert _reject(p).reason == "unsafe_reference"


def test_usd_huge_count_and_truncated(tmp_path):
    p = tmp_path / "huge.usda"
    p.write_text(
        '#usda 1.0\ndef Mesh "m" {\n point3f[] points = [(0,0,0), (1,0,0), (0,1,0)]\n'
        " int[] faceVertexCounts = [2000000000]\n int[] faceVertexIndices = [0, 1, 2]\n}\n"
    )
    exc = _reject(p)
    assert exc.reason == "load_error" and "counts add up" in exc.detail
    p = tmp_path / "cut.usda"
    p.write_text((USDA_QUAD % {"up": "Y", "mpu": 1, "meta": ""})[:200])
    assert _reject(p).reason == "load_error"
    usdz = tmp_path / "q.usdz"
    need_shared()
    data = write_usdz(CORPUS / "artist" / "kenney-platformer-kit" / "arrows.glb", usdz)
    cut = tmp_path / "cut.usdz"
    cut.write_bytes(Path(data).read_bytes()[: os.path.getsize(data) // 2])
    assert _reject(cut).reason == "load_error"


QUAD = [[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 3]]


@pytest.mark.parametrize("zlib", [False, True])
def test_fbx_binary_7(tmp_path, zlib):
    (tmp_path / "b.fbx").write_bytes(binary_fbx(QUAD, [0, 1, 2, -4], zlib=zlib))
    v, f = _faces(tmp_path / "b.fbx")
    np.testing.assert_allclose(v, np.array(QUAD) / 100)  # FBX's default unit: centimetres
    assert f.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_fbx_truncated_huge_count_and_garbage(tmp_path):
    data = binary_fbx(QUAD, [0, 1, 2, -4])
    for cut in (len(data) // 2, 40):
        (tmp_path / "cut.fbx").write_bytes(data[:cut])
        exc = _reject(tmp_path / "cut.fbx")
        assert exc.reason == "truncated_file" and "ufbx" in exc.detail
    for zlib in (False, True):  # an array that declares 2^31 doubles (16 GiB)
        (tmp_path / "huge.fbx").write_bytes(binary_fbx(QUAD, [0, 1, 2, -4], 1 << 31, zlib))
        exc = _reject(tmp_path / "huge.fbx")
        assert exc.reason == "load_error" and "ufbx" in exc.detail
    (tmp_path / "text.fbx").write_text(FBX7.replace("%(unit)s", "1")[:900])  # cut ASCII
    assert _reject(tmp_path / "text.fbx").reason in ("truncated_file", "load_error")
    (tmp_path / "garbage.fbx").write_bytes(b"Kaydara FBX Binary  \x00\x1a\x00" + bytes(range(256)))
    assert _reject(tmp_path / "garbage.fbx").reason in ("truncated_file", "load_error")


def test_fbx_external_files_are_never_opened(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    for name in ("tex.png", "cache.mc"):
        os.mkfifo(tmp_path / name)  # opening one would block: the test would hang
    texture = """    Texture: 300, "Texture::t", "" {
        FileName: "%(out)s/tex.png"
        RelativeFilename: "../tex.png"
    }
    Video: 301, "Video::t", "Clip" {
        Filename: "%(out)s/tex.png"
        RelativeFilename: "../tex.png"
    }
    Geometry: 100,"""
    text = (FBX7 % {"unit": 100}).replace("    Geometry: 100,", texture % {"out": tmp_path}, 1)
    (root / "tex.fbx").write_text(text)
    v, f = _faces(root / "tex.fbx")
    assert len(f) == 4


def test_missing_package_hints():
    assert "bptdata[fbx]" in missing_package("a.fbx", "no ufbx").detail
    assert "bptdata[usd]" in missing_package("a.usdz", "no pxr").detail
    assert "--no-deps bpy" in missing_package("a.blend", "no bpy").detail


# --- Blender files and the round trip ----------------------------------------------------


@needs_bpy
def test_blend_linking_a_library_is_refused(tmp_path):
    import subprocess
    import sys

    lib, main = tmp_path / "lib.blend", tmp_path / "in" / "main.blend"
    main.parent.mkdir()
    code = textwrap.dedent(f"""\
        import bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.mesh.primitive_cube_add()
        bpy.ops.wm.save_as_mainfile(filepath={str(lib)!r})
        bpy.ops.wm.read_factory_settings(use_empty=True)
        with bpy.data.libraries.load({str(lib)!r}, link=True) as (src, dst):
            dst.objects = src.objects
        for o in dst.objects:
            bpy.context.scene.collection.objects.link(o)
        bpy.ops.wm.save_as_mainfile(filepath={str(main)!r})
    """)
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=300)
    exc = _reject(main)
    assert exc.reason == "unsafe_reference" and "library" in exc.detail
    v, f = _faces(lib)  # the library itself is a plain file: a cube (12 triangles)
    assert len(f) == 12


ROUND_TRIP = [
    "kenney-platformer-kit/arrows.glb",  # one mesh at two nodes
    "quaternius-more/platformer_game_pack__Cube_Grass_SideBottom_Tall.glb",  # 3 nodes
    "quaternius/crops_pack_Carrot_2.glb",
]


def _tokens(folder: Path, out: Path) -> dict[str, list[int]]:
    from bptdata.dataset import read_rejects

    got = folder_tokens(folder, out)
    assert read_rejects(out / "meshes").num_rows == 0
    return got


@needs_bpy
@pytest.mark.slow
@pytest.mark.parametrize("dup", [False, True])
def test_round_trip_same_tokens_in_every_format(tmp_path, dup):
    """Blender writes each asset as GLB, FBX (Y up m; Z up cm), OBJ and .blend, usd-core as a
    Z-up centimetre USDZ with instanceable references; all ingest to the same tokens."""
    need_shared()
    glbs = [str(CORPUS / "artist" / p) for p in ROUND_TRIP]
    out = blender_export(glbs, tmp_path / "fmt", dup=dup)
    (out / "usdz").mkdir()
    for g in sorted((out / "glb").glob("*.glb")):
        write_usdz(g, out / "usdz" / (g.stem + ".usdz"))
    want = _tokens(out / "glb", tmp_path / "ds-glb")
    assert len(want) == len(ROUND_TRIP)
    for fmt in ("fbx", "fbx_zcm", "obj", "blend", "usdz"):
        assert _tokens(out / fmt, tmp_path / f"ds-{fmt}") == want, fmt
