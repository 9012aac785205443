"""Safe loading (bptdata.io): the resolvers, header prechecks, archives and array checks."""

from __future__ import annotations

import json
import os
import struct

import numpy as np
import pytest
import trimesh

from bptdata.io import archives, precheck, resolvers, scene
from bptdata.io.load import LoadError, load_mesh, load_mesh_safe
from bptdata.io.precheck import precheck_faces
from bptdata.io.resolvers import SafeResolver, UnsafeReference

from ..conftest import CORPUS, golden_paths, need_shared


@pytest.fixture
def folder(tmp_path):
    inner = tmp_path / "asset"
    (inner / "tex").mkdir(parents=True)
    (inner / "tex" / "a.png").write_bytes(b"png")
    (tmp_path / "secret.txt").write_text("secret")
    os.symlink(tmp_path / "secret.txt", inner / "leak.png")
    return inner


@pytest.mark.parametrize(
    "name",
    [
        "../secret.txt",
        "/etc/passwd",
        "tex/../../secret.txt",
        "http://example.com/a.bin",
        "file:///etc/passwd",
        "leak.png",
        "~/x",
        "",
    ],
)
def test_resolver_refuses_outside_names(folder, name):
    r = SafeResolver(folder / "mesh.obj")
    with pytest.raises(UnsafeReference):
        r.get(name)
    assert r.refused == [name.strip()]


def test_resolver_reads_inside(folder):
    r = SafeResolver(folder / "mesh.obj")
    assert r.get("tex/a.png") == b"png"
    assert r.get("tex/../tex/a.png") == b"png"
    with pytest.raises(FileNotFoundError):
        r.get("a.png")  # no fall back to the bare file name
    sub = r.namespaced("tex")
    assert sub.get("a.png") == b"png"
    with pytest.raises(UnsafeReference):
        sub.get("../../secret.txt")
    assert r.refused == ["../../secret.txt"]  # namespaced resolvers share the record


@pytest.mark.parametrize("native", [True, False])
def test_precheck_faces(tmp_path, monkeypatch, native):
    if not native:
        monkeypatch.setattr(precheck, "_mesh", None)
    sphere = trimesh.creation.icosphere(subdivisions=2)  # 320 faces
    for ext in ["stl", "ply", "off", "obj", "glb"]:
        p = tmp_path / f"s.{ext}"
        sphere.export(p)
        assert precheck_faces(p) == 320, ext
        assert precheck_faces(p, p.read_bytes()) == 320, ext  # the bytes already read
    (tmp_path / "x.dae").write_text("<COLLADA/>")
    assert precheck_faces(tmp_path / "x.dae") is None


def test_precheck_refuses_before_parsing(tmp_path):
    p = tmp_path / "huge.stl"
    # a binary STL header that claims 10^8 triangles, followed by one
    p.write_bytes(b"\0" * 80 + struct.pack("<I", 10**8) + b"\0" * 50)
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(p, max_faces=1000)
    assert exc.value.reason == "truncated_file"
    q = tmp_path / "many.stl"
    trimesh.creation.icosphere(subdivisions=3).export(q)
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(q, max_faces=100)
    assert exc.value.reason == "too_many_faces" and "1280" in exc.value.detail


@pytest.mark.parametrize(
    "text, reason",
    [
        ("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "nonfinite_coords"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99\n", "index_out_of_range"),
        ("v 0 0 0\nv 1 0 0\n", "no_faces"),
    ],
)
def test_array_checks(tmp_path, text, reason):
    p = tmp_path / "m.obj"
    p.write_text(text)
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(p, max_faces=100)
    assert exc.value.reason == reason and str(p) in str(exc.value)


def test_safe_load_equals_plain_load_on_golden_files():
    need_shared()
    for rel in golden_paths()[::10]:
        a = load_mesh(CORPUS / rel)
        b, refused = load_mesh_safe(CORPUS / rel, max_faces=500_000)
        assert refused == []
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)


def _instanced_glb(path, copies: int) -> None:
    """A GLB that places one 80-face sphere ``copies`` times (one mesh, many nodes)."""
    sphere = trimesh.creation.icosphere(subdivisions=1)
    scene = trimesh.Scene()
    for k in range(copies):
        tf = trimesh.transformations.translation_matrix([3.0 * k, 0, 0])
        scene.add_geometry(sphere, geom_name="ball", node_name=f"n{k}", transform=tf)
    scene.export(path)


def test_instances_are_counted_before_the_scene_is_copied(tmp_path, monkeypatch):
    p = tmp_path / "many.glb"
    _instanced_glb(p, 50)  # 4,000 faces placed, 80 stored
    assert load_mesh(p).faces.shape[0] == 50 * 80
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(p, max_faces=1000)  # from the header, before parsing
    assert exc.value.reason == "too_many_faces" and "header declares 4000" in exc.value.detail
    copies = []
    monkeypatch.setattr(scene.np, "concatenate", lambda *a, **k: copies.append(1))
    with pytest.raises(LoadError) as exc:  # the loader's own count, without the header's
        load_mesh_safe(p, max_faces=1000, check_header=False)
    assert exc.value.reason == "too_many_faces" and "4000 faces > 1000" in exc.value.detail
    assert str(p) in str(exc.value) and copies == []  # refused before any concatenation


def _glb(path, doc: dict, binary: bytes = b"") -> None:
    """A GLB file of a glTF document and a binary chunk, both padded to 4 bytes."""
    if binary:
        binary += b"\0" * (-len(binary) % 4)
        doc.setdefault("buffers", [{"byteLength": len(binary)}])
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js
    if binary:
        body += struct.pack("<II", len(binary), 0x004E4942) + binary
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)


def _triangle_doc() -> tuple[dict, bytes]:
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
    binary = pos + np.array([0, 1, 2], np.uint16).tobytes()
    doc = {
        "asset": {"version": "2.0"},
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 6},
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": 3,
                "type": "VEC3",
                "min": [0, 0, 0],
                "max": [1, 1, 0],
            },
            {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
    }
    return doc, binary


def _hostile_graphs(tmp_path) -> dict:
    """Small GLBs (a few KB) whose node graphs or accessors ask for far more than they hold."""
    out = {}
    doc, b = _triangle_doc()  # a cycle through two nodes
    doc["nodes"] = [{"children": [1], "mesh": 0}, {"children": [0], "mesh": 0}]
    doc["scenes"] = [{"nodes": [0]}]
    out["cycle"] = doc, b
    doc, b = _triangle_doc()  # 2^40 paths through 41 nodes
    doc["nodes"] = [{"children": [k + 1, k + 1], "mesh": 0} for k in range(40)] + [{"mesh": 0}]
    doc["scenes"] = [{"nodes": [0]}]
    out["dag"] = doc, b
    doc, b = _triangle_doc()  # a 300M-vertex accessor with no buffer (trimesh fills zeros)
    doc["accessors"].append(
        {
            "componentType": 5126,
            "count": 300_000_000,
            "type": "VEC3",
            "min": [0, 0, 0],
            "max": [0, 0, 0],
        }
    )
    doc["meshes"] = [{"primitives": [{"attributes": {"POSITION": 2}}]}]
    doc["nodes"], doc["scenes"] = [{"mesh": 0}], [{"nodes": [0]}]
    out["bufferless"] = doc, b
    doc, b = _triangle_doc()  # 1000 primitives placed by 1000 nodes
    doc["meshes"] = [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}] * 1000}]
    doc["nodes"] = [{"mesh": 0} for _ in range(1000)]
    doc["scenes"] = [{"nodes": list(range(1000))}]
    out["primitives"] = doc, b
    paths = {}
    for name, (doc, b) in out.items():
        paths[name] = tmp_path / f"{name}.glb"
        _glb(paths[name], doc, b)
        assert paths[name].stat().st_size < 100_000
    return paths


@pytest.mark.parametrize("native", [True, False])
def test_hostile_node_graphs_refused_from_the_header(tmp_path, monkeypatch, native):
    if not native:  # the header read by json.loads, as without the C extension
        monkeypatch.setattr(precheck, "_mesh", None)
    elif precheck._mesh is None:
        pytest.skip("C fast path (bptdata._mesh) not built")
    for name, p in _hostile_graphs(tmp_path).items():
        with pytest.raises(LoadError) as exc:
            load_mesh_safe(p, max_faces=500_000)
        assert exc.value.reason == "too_many_faces", name
        assert "header declares" in exc.value.detail, name


def test_broken_node_graph_is_a_load_error_past_the_header(tmp_path):
    p = _hostile_graphs(tmp_path)["cycle"]
    with pytest.raises(LoadError) as exc:  # trimesh's graph gives up: a reason, not a crash
        load_mesh_safe(p, max_faces=500_000, check_header=False)
    assert exc.value.reason in ("load_error", "too_many_faces") and str(p) in str(exc.value)


def test_every_primitive_of_a_many_primitive_gltf_is_loaded(tmp_path, monkeypatch):
    """No glTF primitive is lost: trimesh up to 5.2.4 named extra primitives' frames with a
    random 24-bit id and never checked it, so a repeat lost one primitive's geometry (once in
    a test run). Here each id trimesh may draw repeats at first; all 40 primitives, each its
    own triangle, must be in the loaded mesh on every trimesh the ranges admit."""
    import random

    doc, b = _triangle_doc()
    doc["meshes"] = [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}] * 40}]
    doc["nodes"] = [{"mesh": 0, "translation": [3.0 * k, 0.0, 0.0]} for k in range(3)]
    doc["scenes"] = [{"nodes": [0, 1, 2]}]
    p = tmp_path / "prims.glb"
    _glb(p, doc, b)
    assert load_mesh(p).faces.shape == (120, 3)
    real = random.getrandbits
    draws = []

    def repeating(k):  # the same id twice in a row, then a new one: pairs collide
        draws.append(1)
        return (12345 + len(draws) // 2) << 100 if k == 128 else real(k)  # the id's bits

    monkeypatch.setattr(random, "getrandbits", repeating)
    raw = load_mesh(p)
    assert raw.faces.shape == (120, 3)
    # each node's 40 primitives, one triangle each, at that node's offset
    per_node = np.bincount((raw.vertices[raw.faces[:, 0], 0] // 3).astype(int))
    assert per_node.tolist() == [40, 40, 40]


def test_trimesh_ids_are_patched_only_during_bptdatas_loads(tmp_path):
    """The guard against repeated ids is bptdata's, not the process's: outside load_mesh,
    trimesh's own unique_id is in place, also after a load that failed."""
    own = trimesh.util.unique_id
    assert own.__module__ == "trimesh.util"
    with scene.fresh_ids():
        assert trimesh.util.unique_id is not own
    assert trimesh.util.unique_id is own
    doc, b = _triangle_doc()
    doc["nodes"], doc["scenes"] = [{"mesh": 0}], [{"nodes": [0]}]
    _glb(tmp_path / "one.glb", doc, b)
    load_mesh(tmp_path / "one.glb")
    (tmp_path / "bad.glb").write_bytes(b"glTF" + bytes(40))
    with pytest.raises(LoadError):
        load_mesh(tmp_path / "bad.glb")
    assert trimesh.util.unique_id is own


def _zip(path, members: dict) -> None:
    import zipfile

    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)


def test_archives_load_whole_or_not_at_all(tmp_path):
    """trimesh drops an archive member that fails to load and keeps the rest; bptdata rejects
    the file naming the member, and otherwise loads what trimesh loads."""
    box = trimesh.creation.box(extents=(1, 2, 3)).export(file_type="obj")
    ball = trimesh.creation.icosphere(1).export(file_type="obj")
    good = tmp_path / "good.zip"
    _zip(good, {"a/box.obj": box, "ball.obj": ball, "notes.txt": "hello"})
    raw = load_mesh(good)
    ref = trimesh.load_scene(str(good), process=False).to_mesh()
    assert np.array_equal(raw.vertices, ref.vertices) and np.array_equal(raw.faces, ref.faces)
    assert len(raw.faces) == 12 + 80

    broken = tmp_path / "broken.zip"
    _zip(broken, {"box.obj": box, "bad.ply": b"ply\nformat binary_little_endian 1.0\nelement"})
    assert len(trimesh.load_scene(str(broken), process=False).to_mesh().faces) == 12  # partial
    with pytest.raises(LoadError, match="archive member bad.ply") as err:
        load_mesh_safe(broken)
    assert err.value.reason == "load_error"

    nested = tmp_path / "nested.zip"
    _zip(nested, {"box.obj": box, "more.zip": good.read_bytes()})
    with pytest.raises(LoadError, match="more.zip is an archive") as err:
        load_mesh_safe(nested)
    assert err.value.reason == "load_error"

    textures = tmp_path / "textures.zip"
    _zip(textures, {"a.png": b"\x89PNG", "b.txt": "x"})
    with pytest.raises(LoadError, match="no mesh file among the 2") as err:
        load_mesh_safe(textures)
    assert err.value.reason == "no_faces"

    import bz2

    single = tmp_path / "box.obj.bz2"
    single.write_bytes(bz2.compress(box.encode()))
    assert len(load_mesh_safe(single)[0].faces) == 12


def _gltf_files(mesh) -> dict:
    """A mesh as trimesh's glTF export: model.gltf and its buffer files (fixed names)."""
    return mesh.export(file_type="gltf")


def test_archive_references_are_relative_to_their_member(tmp_path):
    """Two glTF models in one zip whose buffers have the same names: each reads its own (trimesh's
    ZipResolver looked from the top first, so the second model read the first one's buffer)."""
    small, big = trimesh.creation.box(extents=(1, 1, 1)), trimesh.creation.box(extents=(5, 6, 7))
    members = dict(_gltf_files(small))
    members.update({f"big/{k}": v for k, v in _gltf_files(big).items()})
    assert any(k.startswith("big/") and k[4:] in members for k in members)  # same buffer names
    path = tmp_path / "two.zip"
    _zip(path, members)
    raw = load_mesh(path)
    assert len(raw.faces) == 24
    assert sorted(map(tuple, raw.vertices)) == sorted(
        map(tuple, np.concatenate([small.vertices, big.vertices]))
    )
    # the usual "zip a folder" layout: a glTF and its buffer under a folder
    path = tmp_path / "folder.zip"
    _zip(path, {f"model/{k}": v for k, v in _gltf_files(big).items()})
    assert len(load_mesh(path).faces) == 12


def test_archive_members_refused_outside_the_archive(tmp_path):
    """A member's reference that is absolute or climbs out of the archive is refused (and
    recorded), never read from disk."""
    gltf = json.loads(_gltf_files(trimesh.creation.box())["model.gltf"])
    secret = tmp_path / "secret.bin"
    secret.write_bytes(b"\0" * 4096)
    for uri in (str(secret), "../../secret.bin", "a/../../../secret.bin", "file:///etc/passwd"):
        gltf["buffers"][0]["uri"] = uri
        path = tmp_path / "out.zip"
        _zip(path, {"x/model.gltf": json.dumps(gltf)})
        with pytest.raises(LoadError) as err:
            load_mesh_safe(path)
        assert err.value.reason == "unsafe_reference", uri


def test_percent_encoded_references_are_decoded(tmp_path):
    """A glTF URI is percent-encoded (``my%20buffer.bin`` names ``my buffer.bin``, as
    exporters write it; trimesh looked for the name as written and the mesh failed to load),
    on disk and in an archive; a decoded name gets the same checks, and a name as written
    that exists is read as it is."""
    files = _gltf_files(trimesh.creation.box(extents=(1, 2, 3)))
    gltf = json.loads(files.pop("model.gltf"))
    renamed = {}
    for k, buf in enumerate(gltf["buffers"]):
        renamed[f"my buffer {k}.bin"] = files[buf["uri"]]
        buf["uri"] = f"my%20buffer%20{k}.bin"
    members = {"m/model.gltf": json.dumps(gltf), **{f"m/{k}": v for k, v in renamed.items()}}
    disk = tmp_path / "disk"
    for name, data in members.items():
        (disk / name).parent.mkdir(parents=True, exist_ok=True)
        (disk / name).write_bytes(data if isinstance(data, bytes) else data.encode())
    path = tmp_path / "encoded.zip"
    _zip(path, members)
    for p in (disk / "m" / "model.gltf", path):
        raw, refused = load_mesh_safe(p)
        assert len(raw.faces) == 12 and np.ptp(raw.vertices, axis=0).tolist() == [1, 2, 3]
        assert refused == []
    # the name as written first: a file literally named with a percent sign
    zeros = b"\0" * len(renamed["my buffer 1.bin"])  # the positions' buffer
    (disk / "m" / "my%20buffer%201.bin").write_bytes(zeros)
    raw, _ = load_mesh_safe(disk / "m" / "model.gltf")
    assert np.ptp(raw.vertices, axis=0).tolist() == [0, 0, 0]  # the zeros were read
    # a decoded name is not stripped into another one (" x.bin" is not "x.bin")
    assert resolvers.ArchiveResolver({"x.bin": b"X"}).get("x.bin") == b"X"
    for name in ("%20x.bin", "x.bin%20"):
        with pytest.raises(FileNotFoundError):
            resolvers.ArchiveResolver({"x.bin": b"X"}).get(name)
    # %2e%2e/ is ../: refused, never read
    (tmp_path / "secret.bin").write_bytes(renamed["my buffer 0.bin"])
    gltf["buffers"][0]["uri"] = "%2e%2e/%2e%2e/secret.bin"
    (disk / "m" / "model.gltf").write_text(json.dumps(gltf))
    _zip(path, {"m/model.gltf": json.dumps(gltf)})
    for p in (disk / "m" / "model.gltf", path):
        with pytest.raises(LoadError) as err:
            load_mesh_safe(p)
        assert err.value.reason == "unsafe_reference", p


def test_archives_never_drop_a_member_silently(tmp_path):
    import io
    import tarfile
    import zipfile

    box = trimesh.creation.box(extents=(1, 2, 3)).export(file_type="obj")
    ball = trimesh.creation.icosphere(1).export(file_type="obj")
    # a format trimesh reads only with an optional package (or not at all): named, not skipped
    path = tmp_path / "dae.zip"
    _zip(path, {"a.obj": box, "b.dae": b"<COLLADA>broken"})
    with pytest.raises(LoadError, match="archive member b.dae"):
        load_mesh_safe(path)
    # two members of one name: trimesh kept the last
    path = tmp_path / "twice.zip"
    with zipfile.ZipFile(path, "w") as z, pytest.warns(UserWarning, match="Duplicate name"):
        z.writestr("a.obj", ball)
        z.writestr("a.obj", box)
    with pytest.raises(LoadError, match="two members named a.obj"):
        load_mesh_safe(path)
    # tar links: trimesh skipped them; a link is read as its target in the archive, and one
    # to nothing there named like a mesh is an error
    path = tmp_path / "links.tar.gz"
    with tarfile.open(path, "w:gz") as t:
        info = tarfile.TarInfo("a.obj")
        info.size = len(box)
        t.addfile(info, io.BytesIO(box.encode()))
        link = tarfile.TarInfo("b.obj")
        link.type, link.linkname = tarfile.LNKTYPE, "a.obj"
        t.addfile(link)
    assert len(load_mesh_safe(path)[0].faces) == 24
    path = tmp_path / "dangling.tar.gz"
    with tarfile.open(path, "w:gz") as t:
        link = tarfile.TarInfo("c.obj")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        t.addfile(link)
    with pytest.raises(LoadError, match="c.obj is a link to nothing in the archive"):
        load_mesh_safe(path)
    # tar.bz2 (trimesh read it as one bz2 member and found no mesh)
    path = tmp_path / "both.tar.bz2"
    with tarfile.open(path, "w:bz2") as t:
        for name, text in (("a.obj", box), ("sub/b.obj", ball)):
            info = tarfile.TarInfo(name)
            info.size = len(text)
            t.addfile(info, io.BytesIO(text.encode()))
    assert len(load_mesh_safe(path)[0].faces) == 12 + 80
    # macOS's resource forks are not meshes
    path = tmp_path / "mac.zip"
    glb = trimesh.creation.box().export(file_type="glb")
    _zip(path, {"m/box.glb": glb, "__MACOSX/m/._box.glb": b"\0\5\26\7 resource fork"})
    assert len(load_mesh_safe(path)[0].faces) == 12


def test_a_bz2_member_is_named_without_its_folder(tmp_path):
    """A broken .bz2's detail names the file inside, not the absolute path of the input."""
    import bz2

    path = tmp_path / "deep" / "bad.ply.bz2"
    path.parent.mkdir()
    path.write_bytes(bz2.compress(b"ply\nformat ascii 1.0\nelement vertex 1\nend_header\n1 2\n"))
    with pytest.raises(LoadError) as err:
        load_mesh_safe(path)
    assert err.value.detail.startswith("archive member bad.ply: ")


def test_archive_member_names_are_normalized(tmp_path):
    """``./``, ``//`` and backslash member names (``tar -C dir .``, old Windows zippers) are the
    same names as their references, and two spellings of one name are still two members."""
    import io
    import tarfile
    import zipfile

    ball = trimesh.creation.icosphere(1)
    gltf = _gltf_files(ball)
    path = tmp_path / "dot.tar.gz"
    with tarfile.open(path, "w:gz") as t:
        for k, v in gltf.items():
            info = tarfile.TarInfo(f"./{k}")
            info.size = len(v)
            t.addfile(info, io.BytesIO(v))
    assert len(load_mesh_safe(path)[0].faces) == 80
    path = tmp_path / "windows.zip"
    _zip(path, {f"model\\{k}": v for k, v in gltf.items()})
    assert len(load_mesh_safe(path)[0].faces) == 80
    glb = ball.export(file_type="glb")
    path = tmp_path / "twice.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("Duck.glb", glb)
        z.writestr("./Duck.glb", glb)
    with pytest.raises(LoadError, match="two members named Duck.glb"):
        load_mesh_safe(path)


def test_archive_members_get_the_checks_files_get(tmp_path):
    """A truncated GLB member is ``truncated_file``, an empty buffer name ``unsafe_reference``
    (as on disk), and one member's refused reference does not relabel another's failure."""
    glb = trimesh.creation.box().export(file_type="glb")
    path = tmp_path / "trunc.zip"
    _zip(path, {"t.glb": glb[: len(glb) - 64]})
    with pytest.raises(LoadError, match="archive member t.glb") as err:
        load_mesh_safe(path)
    assert err.value.reason == "truncated_file"
    gltf = json.loads(_gltf_files(trimesh.creation.box())["model.gltf"])
    gltf["buffers"][0]["uri"] = ""
    path = tmp_path / "empty-uri.zip"
    _zip(path, {"model.gltf": json.dumps(gltf)})
    with pytest.raises(LoadError) as err:
        load_mesh_safe(path)
    assert err.value.reason == "unsafe_reference"
    obj = "mtllib /etc/passwd\n" + trimesh.creation.box().export(file_type="obj")
    path = tmp_path / "two-failures.zip"
    _zip(path, {"a.obj": obj, "b.glb": b"glTF-not-really"})
    with pytest.raises(LoadError, match="archive member b.glb") as err:
        load_mesh_safe(path)
    assert err.value.reason in ("load_error", "truncated_file")


def _zip_symlink(z, name: str, target: str) -> None:
    """A symbolic link as ``zip --symlinks`` stores it: the target's name, with S_IFLNK."""
    import stat
    import zipfile

    info = zipfile.ZipInfo(name)
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    z.writestr(info, target)


def test_archive_links_of_zips_and_tar_cycles(tmp_path):
    """A zip's symbolic link is read as its target in the archive (its data is the target's
    name), a chain of them followed from each link's folder; a tar cycle of links is a link to nothing: left out when not a mesh, an error when
    named like one."""
    import io
    import tarfile
    import zipfile

    stl = trimesh.creation.box().export(file_type="stl")

    def zip_with(name, real, *links):
        path = tmp_path / name
        with zipfile.ZipFile(path, "w") as z:
            z.writestr(real, stl)
            for link, target in links:
                _zip_symlink(z, link, target)
        return path

    path = zip_with(
        "links.zip", "real/box.stl", ("link.stl", "real/box.stl"), ("chain.stl", "link.stl")
    )
    assert len(load_mesh_safe(path)[0].faces) == 36
    # a chain is followed from each link's own folder: b/real.stl, not a/real.stl
    path = zip_with(
        "chain.zip", "b/real.stl", ("a/l1.stl", "../b/l2.stl"), ("b/l2.stl", "real.stl")
    )
    assert len(load_mesh_safe(path)[0].faces) == 36
    for name, target in [("gone.stl", "../outside.stl"), ("abs.stl", "/box.stl")]:
        # out of the archive; an absolute target is on the disk, not the archive's box.stl
        with pytest.raises(LoadError, match=f"{name} is a link to nothing"):
            load_mesh_safe(zip_with(f"{name}.zip", "box.stl", (name, target)))
    path = tmp_path / "two-links.zip"
    with zipfile.ZipFile(path, "w") as z, pytest.warns(UserWarning, match="Duplicate name"):
        z.writestr("box.stl", stl)
        _zip_symlink(z, "l.stl", "box.stl")
        _zip_symlink(z, "l.stl", "box.stl")
    with pytest.raises(LoadError, match="two members named l.stl"):
        load_mesh_safe(path)

    def tar_with(*links):
        path = tmp_path / "cycle.tar.gz"
        with tarfile.open(path, "w:gz") as t:
            info = tarfile.TarInfo("box.stl")
            info.size = len(stl)
            t.addfile(info, io.BytesIO(stl))
            for name, target in links:
                link = tarfile.TarInfo(name)
                link.type, link.linkname = tarfile.SYMTYPE, target
                t.addfile(link)
        return path

    path = tar_with(("a.png", "b.png"), ("b.png", "a.png"), ("self.png", "self.png"))
    assert len(load_mesh_safe(path)[0].faces) == 12
    with pytest.raises(LoadError, match="loop.obj is a link to nothing"):
        load_mesh_safe(tar_with(("loop.obj", "loop.obj")))


@pytest.fixture
def gzip_backward_seeks(monkeypatch) -> list[int]:
    """The backward seeks made on gzip streams meanwhile (each decompresses from the start)."""
    import gzip

    backward = []
    seek = gzip.GzipFile.seek

    def counted(self, offset, whence=0):
        if whence == 0 and offset < self.tell():
            backward.append(offset)
        return seek(self, offset, whence)

    monkeypatch.setattr(gzip.GzipFile, "seek", counted)
    return backward


def test_tar_links_are_read_from_the_members_already_read(tmp_path, gzip_backward_seeks):
    """A tar's links take their targets' bytes from the one pass over the stream: a gzip
    stream seeks back only by decompressing again from its start (a link pointing back, for
    each link: quadratic), and the end check used to seek back too. Hard links find earlier
    members (chains too), symbolic links any member relative to their folder; an absolute
    target points out of the archive."""
    import io
    import tarfile

    box = trimesh.creation.box().export(file_type="stl")
    ball = trimesh.creation.icosphere(1).export(file_type="stl")

    def tar_of(path, entries):
        with tarfile.open(path, "w:gz") as t:
            for name, kind, what in entries:
                info = tarfile.TarInfo(name)
                if kind == "file":
                    info.size = len(what)
                    t.addfile(info, io.BytesIO(what))
                else:
                    info.type, info.linkname = kind, what
                    t.addfile(info)
        return path

    path = tar_of(
        tmp_path / "links.tar.gz",
        [
            ("real/box.stl", "file", box),
            ("hard.stl", tarfile.LNKTYPE, "real/box.stl"),
            ("hard2.stl", tarfile.LNKTYPE, "hard.stl"),  # a link to a link
            ("sub/early.stl", tarfile.SYMTYPE, "../real/ball.stl"),  # to a later member
            ("sub/abs.png", tarfile.SYMTYPE, "/real/box.stl"),  # out: not a mesh, left out
            ("real/ball.stl", "file", ball),
        ],
    )
    files = archives.archive_files(path)
    assert sorted(files) == [
        "hard.stl",
        "hard2.stl",
        "real/ball.stl",
        "real/box.stl",
        "sub/early.stl",
    ]
    assert files["hard2.stl"] == files["hard.stl"] == box and files["sub/early.stl"] == ball
    assert len(load_mesh_safe(path, max_bytes=10 * len(ball))[0].faces) == 3 * 12 + 2 * 80
    assert gzip_backward_seeks == []
    for name, kind, target in [
        ("abs.stl", tarfile.SYMTYPE, "/box.stl"),
        ("ahead.stl", tarfile.LNKTYPE, "later.stl"),  # a hard link's target comes first
    ]:
        path = tar_of(
            tmp_path / f"{name}.tar.gz",
            [("box.stl", "file", box), (name, kind, target), ("later.stl", "file", box)],
        )
        with pytest.raises(LoadError, match=f"{name} is a link to nothing"):
            load_mesh_safe(path)


def test_tar_link_and_stream_corner_cases(tmp_path, gzip_backward_seeks):
    """A hard link finds the last member of its name before it (a later member of that name
    does not hide it); a sparse member whose map reads more than it stores is refused at once
    (tarfile would seek back to the next header: the stream decompressed again from its start,
    once per member: a 189 KB tar.gz of 500 of them cost 5 s under a 10 MB limit); a zip
    cycle of links is a link to nothing (it read unrelated top-level members of the names)."""
    import gzip
    import io
    import stat
    import tarfile
    import zipfile

    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode="w") as t:
        info = tarfile.TarInfo("a.png")
        info.size = 1
        t.addfile(info, io.BytesIO(b"x"))
        for name, kind, target in (
            ("L.obj", tarfile.LNKTYPE, "a.png"),
            ("a.png", tarfile.SYMTYPE, "gone.png"),
        ):
            info = tarfile.TarInfo(name)
            info.type, info.linkname = kind, target
            t.addfile(info)
    path = tmp_path / "later.tar.gz"
    path.write_bytes(gzip.compress(raw.getvalue()))
    assert archives.archive_files(path) == {"a.png": b"x", "L.obj": b"x"}

    def sparse_header(name, realsize):  # stores nothing, maps realsize bytes of data
        info = tarfile.TarInfo(name)
        info.type, info.size = tarfile.GNUTYPE_SPARSE, 0
        h = bytearray(info.tobuf(tarfile.GNU_FORMAT))
        h[386:398] = tarfile.itn(0, 12, tarfile.GNU_FORMAT)
        h[398:410] = h[483:495] = tarfile.itn(realsize, 12, tarfile.GNU_FORMAT)
        h[148:156] = b"        "
        h[148:156] = b"%06o\0 " % sum(h[:512])
        return bytes(h)

    body = b"".join(sparse_header(f"s{i}.png", 9000) for i in range(3)) + b"\0" * 10_000
    path = tmp_path / "sparse.tar.gz"
    path.write_bytes(gzip.compress(body))
    with pytest.raises(LoadError, match="s0.png reads past its stored data"):
        archives.archive_files(path, max_bytes=10_000_000)
    assert gzip_backward_seeks == []

    path = tmp_path / "cycle.zip"
    box = trimesh.creation.box().export(file_type="stl")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("a.stl", box)
        z.writestr("b.stl", box)
        for name, target in (("sub/a.stl", "b.stl"), ("sub/b.stl", "a.stl")):
            info = zipfile.ZipInfo(name)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            z.writestr(info, target)
    with pytest.raises(LoadError, match="is a link to nothing"):
        load_mesh_safe(path)


def test_tar_stream_gives_the_bytes_at_an_offset():
    """``_TarStream.block_at``: kept bytes where they are there, else read again, right after
    reads, forward seeks and backward ones."""
    import io

    data = os.urandom(300_000)
    for moves in (
        [("read", 4096)],
        [("read", 4096), ("seek", 1024)],
        [("read", 200_000), ("seek", 250_000), ("read", 700)],
        [("read", 100), ("read", 100_000)],
    ):
        s = archives._TarStream(io.BytesIO(data), None, "x")
        for what, n in moves:
            s.read(n) if what == "read" else s.seek(n)
        for offset in (0, 1024, 3000, 4096, 150_000, 250_000, 250_700):
            here = s.tell()
            if offset <= here:
                assert s.block_at(offset, 4096) == data[offset : offset + 4096], (moves, offset)
            s.seek(here)


def test_a_refused_reference_never_relabels_another_members_failure(tmp_path):
    obj = "mtllib /etc/hostname\n" + trimesh.creation.box().export(file_type="obj")
    path = tmp_path / "mixed.zip"
    inner = tmp_path / "inner.zip"
    _zip(inner, {"x.obj": obj})
    _zip(path, {"a.obj": obj, "inner.zip": inner.read_bytes()})
    with pytest.raises(LoadError, match="inner.zip is an archive") as err:
        load_mesh_safe(path)
    assert err.value.reason == "load_error"


def test_archives_that_unpack_too_large_are_refused_unread(tmp_path, monkeypatch):
    """A zip or tar declares its sizes: more than ``max_bytes`` is ``too_large_file`` before a
    byte is unpacked (a zip bomb); a bz2 is counted as it is read."""
    import bz2
    import io
    import tarfile
    import zipfile

    obj = trimesh.creation.box().export(file_type="obj") + "#" * 100_000 + "\n"
    big = tmp_path / "big.zip"
    with zipfile.ZipFile(big, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("a.obj", obj)
    assert big.stat().st_size < 2_000
    tgz = tmp_path / "big.tar.gz"
    with tarfile.open(tgz, "w:gz") as t:
        info = tarfile.TarInfo("a.obj")
        info.size = len(obj)
        t.addfile(info, io.BytesIO(obj.encode()))
    single = tmp_path / "a.obj.bz2"
    single.write_bytes(bz2.compress(obj.encode()))
    monkeypatch.setattr(zipfile.ZipFile, "open", lambda *a: pytest.fail("read a zip member"))
    with pytest.raises(LoadError, match="unpacks to at least 100") as err:
        load_mesh_safe(big, max_bytes=50_000)
    assert err.value.reason == "too_large_file"
    monkeypatch.undo()
    for path in (tgz, single):
        with pytest.raises(LoadError, match="the archive unpacks to") as err:
            load_mesh_safe(path, max_bytes=50_000)
        assert err.value.reason == "too_large_file"
        assert len(load_mesh_safe(path, max_bytes=200_000)[0].faces) == 12
    assert len(load_mesh_safe(big, max_bytes=200_000)[0].faces) == 12


def test_links_count_towards_what_an_archive_unpacks(tmp_path):
    """Many links to one member unpack (and parse) it many times: they count."""
    import io
    import tarfile
    import zipfile

    obj = trimesh.creation.box().export(file_type="obj") + "#" * 10_000 + "\n"
    path = tmp_path / "links.tar.gz"
    with tarfile.open(path, "w:gz") as t:
        info = tarfile.TarInfo("a.obj")
        info.size = len(obj)
        t.addfile(info, io.BytesIO(obj.encode()))
        for k in range(20):
            link = tarfile.TarInfo(f"l{k}.obj")
            link.type, link.linkname = tarfile.LNKTYPE, "a.obj"
            t.addfile(link)
    with pytest.raises(LoadError, match="unpacks to at least") as err:
        load_mesh_safe(path, max_bytes=100_000)
    assert err.value.reason == "too_large_file"
    path = tmp_path / "links.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("a.obj", obj)
        for k in range(20):
            _zip_symlink(z, f"l{k}.obj", "a.obj")
    with pytest.raises(LoadError, match="unpacks to at least") as err:
        load_mesh_safe(path, max_bytes=100_000)
    assert err.value.reason == "too_large_file"


def test_tar_header_records_and_early_links_stay_within_the_budget(tmp_path):
    """tarfile reads a long-name (GNU or pax) record whole, and a symbolic link may come before
    its target: the tar's decompressed stream is cut at the budget, so neither unpacks past it;
    zip members compressed with bzip2 or lzma (whose pieces zipfile unpacks unbounded) are not
    read."""
    import io
    import tarfile
    import zipfile

    obj = trimesh.creation.box().export(file_type="obj")

    def member(name, text):
        info = tarfile.TarInfo(name)
        info.size = len(text)
        return info, io.BytesIO(text.encode())

    for fmt in (tarfile.GNU_FORMAT, tarfile.PAX_FORMAT):
        path = tmp_path / f"longname-{fmt}.tar.bz2"
        with tarfile.open(path, "w:bz2", format=fmt) as t:
            t.addfile(*member("x" * 3_000_000 + ".png", "p"))
            t.addfile(*member("a.obj", obj))
        assert path.stat().st_size < 2_000
        with pytest.raises(LoadError, match="a tar stream of more than 1248576") as err:
            load_mesh_safe(path, max_bytes=100_000)
        assert err.value.reason == "too_large_file"
        assert len(load_mesh_safe(path, max_bytes=4_000_000)[0].faces) == 12
    path = tmp_path / "early-link.tar.gz"
    with tarfile.open(path, "w:gz") as t:
        link = tarfile.TarInfo("link.obj")
        link.type, link.linkname = tarfile.SYMTYPE, "big.obj"
        t.addfile(link)
        t.addfile(*member("big.obj", obj + "#" * 300_000 + "\n"))
    with pytest.raises(LoadError, match="the archive unpacks to") as err:
        load_mesh_safe(path, max_bytes=100_000)
    assert err.value.reason == "too_large_file"
    # a global pax header's keys are copied into every member after it
    path = tmp_path / "pax-global.tar.gz"
    keys = {f"k{i}": "v" for i in range(1000)}
    with tarfile.open(path, "w:gz", format=tarfile.PAX_FORMAT, pax_headers=keys) as t:
        info, data = member("a.obj", obj)
        info.pax_headers = {"comment": "its own extended header"}
        t.addfile(info, data)
    with pytest.raises(LoadError, match="a.obj: 1001 pax header keys") as err:
        load_mesh_safe(path, max_bytes=100_000)
    assert err.value.reason == "too_large_file"
    path = tmp_path / "bzip2.zip"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_BZIP2) as z:
        z.writestr("a.obj", obj)
    with pytest.raises(LoadError, match="a.obj: bzip2 compression is not read"):
        load_mesh_safe(path, max_bytes=100_000)
    assert len(load_mesh_safe(path)[0].faces) == 12  # no budget: read as trimesh would


def test_tar_headers_and_padding_do_not_count_as_contents(tmp_path):
    """A tar holds a 512-byte header and padding per member: one just under the budget, or
    many tiny members, load as the same files zipped do."""
    import io
    import tarfile

    text = trimesh.creation.box().export(file_type="obj")
    one = text + "#" * (99_500 - len(text) - 1) + "\n"
    path = tmp_path / "near.tar.gz"
    with tarfile.open(path, "w:gz") as t:
        info = tarfile.TarInfo("sub/m.obj")
        info.size = len(one)
        t.addfile(info, io.BytesIO(one.encode()))
    assert len(load_mesh_safe(path, max_bytes=100_000)[0].faces) == 12
    path = tmp_path / "many.tar.bz2"
    with tarfile.open(path, "w:bz2") as t:
        for k in range(120):
            info = tarfile.TarInfo(f"parts/{k:03d}.mtl")
            info.size = 30
            t.addfile(info, io.BytesIO(b"#" * 29 + b"\n"))
        info = tarfile.TarInfo("m.obj")
        info.size = len(text)
        t.addfile(info, io.BytesIO(text.encode()))
    assert len(load_mesh_safe(path, max_bytes=100_000)[0].faces) == 12
    # pax headers (times, as GNU tar --format=pax writes them) are not the file's bytes
    path = tmp_path / "near-pax.tar.gz"
    with tarfile.open(path, "w:gz", format=tarfile.PAX_FORMAT) as t:
        info = tarfile.TarInfo("sub/m.obj")
        info.size = len(one)
        info.pax_headers = {"mtime": "1.5", "atime": "1.5", "ctime": "1.5", "comment": "x" * 200}
        t.addfile(info, io.BytesIO(one.encode()))
    assert len(load_mesh_safe(path, max_bytes=100_000)[0].faces) == 12


def test_a_tar_read_past_an_unreadable_header_is_refused(tmp_path):
    """tarfile ends quietly at a header it cannot read after the first (a pax ``size`` of
    ``0x10``): the members after it would be lost without a word."""
    import io
    import tarfile

    obj = trimesh.creation.box().export(file_type="obj").encode()
    path = tmp_path / "stops.tar.gz"
    with tarfile.open(path, "w:gz", format=tarfile.PAX_FORMAT) as t:
        for name in ("a.obj", "bad.dat", "b.obj"):
            info = tarfile.TarInfo(name)
            data = b"abc" if name == "bad.dat" else obj
            info.size = len(data)
            if name == "bad.dat":
                info.pax_headers = {"size": "0x10"}
            t.addfile(info, io.BytesIO(data))
    assert "b.obj" not in [m.name for m in tarfile.open(path)]  # what tarfile itself sees
    with pytest.raises(LoadError, match="unreadable tar header at byte") as err:
        load_mesh_safe(path)
    assert err.value.reason == "load_error"


def test_tar_declared_sizes_and_pax_keys_cannot_cheat_the_budget(tmp_path):
    """A negative pax ``size`` would credit the budget: refused. 250 global pax keys (under the
    per-member cap) copied into thousands of members count as what they cost."""
    import io
    import tarfile

    obj = trimesh.creation.box().export(file_type="obj").encode()
    path = tmp_path / "negative.tar.gz"
    with tarfile.open(path, "w:gz", format=tarfile.PAX_FORMAT) as t:
        link = tarfile.TarInfo("credit")
        link.type, link.linkname = tarfile.SYMTYPE, "m.obj"
        link.pax_headers = {"size": str(-(10**15))}
        t.addfile(link)
        info = tarfile.TarInfo("m.obj")
        info.size = len(obj)
        t.addfile(info, io.BytesIO(obj))
    with pytest.raises(LoadError, match="credit declares -1000000000000000 bytes"):
        load_mesh_safe(path, max_bytes=100_000)
    path = tmp_path / "global.tar.gz"
    keys = {f"key{i:03d}": "value" for i in range(250)}
    with tarfile.open(path, "w:gz", format=tarfile.PAX_FORMAT, pax_headers=keys) as t:
        for k in range(2_000):
            info = tarfile.TarInfo(f"e{k}.txt")
            info.pax_headers = {"comment": "c"}  # its own extended header: the keys are copied
            t.addfile(info, io.BytesIO(b""))
    with pytest.raises(LoadError, match="pax headers hold about") as err:
        load_mesh_safe(path, max_bytes=1_000_000)
    assert err.value.reason == "too_large_file"
