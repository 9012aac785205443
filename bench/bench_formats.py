"""One asset in several formats: identical tokens, and load time per file by format.

Corpus GLBs (../shared/corpus/artist) are written again by Blender (GLB, FBX Y-up metres, FBX
Z-up centimetres, OBJ, .blend; some scenes with a moved and turned linked duplicate: an
instance), by usd-core (USDZ, Z up in centimetres, shared meshes as instanceable
references) and by trimesh's OBJ exporter at 17 decimals (``obj17``). Each format's folder is ingested and tokenized; the tokens of every asset are
compared with those of Blender's GLB. Then every file is loaded with
:func:`bptdata.io.load.load_mesh_safe` (CPU seconds, best of ``--repeat``, formats interleaved
per asset), and the FBX files also with assimp (``assimp_py``, when installed) to compare the
two FBX readers: how many give the GLB's quantized mesh, and their time.

Needs bpy, ufbx and usd-core (``pip install 'bptdata[fbx,usd,blend]'`` and bpy)::

    nice -n 10 .venv/bin/python bench/bench_formats.py --assets 24
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bptdata.io.load import load_mesh_safe  # noqa: E402
from bptdata.quantize import preprocess  # noqa: E402
from tests.io.format_fixtures import (  # noqa: E402
    blender_export,
    folder_tokens,
    write_obj,
    write_usdz,
)

CORPUS = ROOT.parent / "shared" / "corpus" / "artist"
FORMATS = {"glb": "glb", "fbx": "fbx", "fbx_zcm": "fbx", "obj": "obj", "blend": "blend"}
FORMATS.update({"obj17": "obj", "usdz": "usdz"})


def pick(n: int, max_faces: int) -> list[Path]:
    """``n`` corpus GLBs of at most ``max_faces`` faces, spread over the sorted list, those
    whose scene has several nodes or instances first among equals (always included)."""
    import trimesh

    chosen, plain = [], []
    for p in sorted(CORPUS.glob("*/*.glb")):
        scene = trimesh.load_scene(p, process=False)
        nodes = scene.graph.nodes_geometry
        faces = sum(len(scene.geometry[scene.graph[n][1]].faces) for n in nodes)
        if faces > max_faces:
            continue
        names = [scene.graph[n][1] for n in nodes]
        (chosen if len(names) > 1 else plain).append(p)
    take = chosen[: n // 3]
    step = max(1, len(plain) // max(1, n - len(take)))
    take += plain[::step][: n - len(take)]
    return take


def quantized(v, f) -> bytes:
    q = preprocess(v, f, 7, True)
    return q.vertices.tobytes() + q.faces.tobytes()


def assimp_load(path: str):
    """Vertices and faces of ``path`` read by assimp, node transforms baked in."""
    import assimp_py as ai

    scene = ai.import_file(path, ai.Process_Triangulate | ai.Process_PreTransformVertices)
    verts, faces, off = [], [], 0
    for m in scene.meshes:
        v = np.frombuffer(m.vertices, dtype=np.float32).reshape(-1, 3).astype(np.float64)
        f = np.frombuffer(m.indices, dtype=np.uint32).reshape(-1, 3).astype(np.int64)
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def cpu(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--assets", type=int, default=24)
    ap.add_argument("--max-faces", type=int, default=20000)
    ap.add_argument("--dup", type=int, default=4, help="of them, scenes given a linked duplicate")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    glbs = pick(args.assets, args.max_faces)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.time()
        out = tmp / "fmt"
        blender_export([str(p) for p in glbs[args.dup :]], out)
        blender_export([str(p) for p in glbs[: args.dup]], out, dup=True)
        (out / "usdz").mkdir()
        (out / "obj17").mkdir()
        for g in sorted((out / "glb").glob("*.glb")):
            write_usdz(g, out / "usdz" / (g.stem + ".usdz"))
            write_obj(g, out / "obj17" / (g.stem + ".obj"))
        print(f"{len(glbs)} assets written in {len(FORMATS)} formats in {time.time() - t0:.0f} s")
        want = folder_tokens(out / "glb", tmp / "ds-glb")
        print(f"glb: {len(want)} rows kept")
        for fmt in FORMATS:
            if fmt == "glb":
                continue
            got = folder_tokens(out / fmt, tmp / f"ds-{fmt}")
            same = sum(got.get(k) == v for k, v in want.items())
            print(f"{fmt:8s} {same}/{len(want)} assets with identical tokens, {len(got)} rows")
        # load time per file, formats side by side
        times: dict[str, list[float]] = {f: [] for f in FORMATS}
        times["fbx (assimp)"] = []
        assimp_same = 0
        for g in sorted((out / "glb").glob("*.glb")):
            ref = None
            for fmt, ext in FORMATS.items():
                path = str(out / fmt / f"{g.stem}.{ext}")
                dt, (raw, _) = cpu(lambda path=path: load_mesh_safe(path), args.repeat)
                times[fmt].append(dt)
                if fmt == "glb":
                    ref = quantized(raw.vertices, raw.faces)
            try:
                path = str(out / "fbx" / f"{g.stem}.fbx")
                dt, (v, f) = cpu(lambda path=path: assimp_load(path), args.repeat)
            except ImportError:
                continue
            times["fbx (assimp)"].append(dt)
            assimp_same += quantized(v, f) == ref
        print(f"\nload_mesh_safe CPU ms per file ({len(want)} assets, best of {args.repeat}):")
        print(f"{'format':14s} {'median':>8s} {'mean':>8s} {'total':>8s}")
        for fmt, ts in times.items():
            if ts:
                ms = np.array(ts) * 1000
                print(f"{fmt:14s} {np.median(ms):8.2f} {ms.mean():8.2f} {ms.sum():8.1f}")
        if times["fbx (assimp)"]:
            n = len(times["fbx (assimp)"])
            print(f"assimp FBX (node transforms baked): {assimp_same}/{n} give the GLB's mesh")


if __name__ == "__main__":
    main()
