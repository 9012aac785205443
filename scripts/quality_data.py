"""The quality model's data: artist files and the reduced scans made from ../shared/corpus.

Every artist file of labels.csv is a positive, in its group (a Kenney kit, a Quaternius pack:
the file name's prefix). The negatives are made as the world makes them, from the corpus's scan
and sculpt sources and from isotropic remeshes of a seeded sample of artist files, by the
reduction tools of :data:`TOOLS` to face counts from 300 to 10,000; each negative belongs to
its source's group (a scan with every mesh derived from it; an artist remesh with its pack), so
that a group held out takes everything made from it along.

The meshes made are cached under ``--cache`` (outside the repository: ``meshes/*.npz``), so a
second run only measures; :func:`samples` measures each with bptdata's own preprocessing and
measures and caches those too (``features-<hash of the measuring code>.json``). Seeded: the
same corpus gives the same meshes. Used by scripts/fit_quality.py.
"""

from __future__ import annotations

import csv
import hashlib
import json
import re
import sys
import zlib
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bptdata.ingest.config import MetricsConfig  # noqa: E402
from bptdata.io.load import load_mesh  # noqa: E402
from bptdata.metrics import measure  # noqa: E402
from bptdata.quantize import preprocess  # noqa: E402

SEED = 24
#: the face counts aimed at (each jittered down by up to 15%, seeded)
TARGETS = [300, 600, 1200, 2500, 5000, 10000]
#: scan and sculpt files: their source (a scan's versions are one source)
SCAN_SOURCE = {
    "scan/stanford-bunny-dec95.obj": "bunny",
    "scan/stanford-bunny.obj": "bunny",
    "scan/bunny.off": "bunny",
    "scan/fertility-dec70.obj": "fertility",
    "scan/fertility.off": "fertility",
    "scan/camel.obj": "camel",
    "scan/camelhead.off": "camel",
}
#: the corpus's marching-cubes files and the artist file each was made from
MC_SOURCE = {
    "dense/mc-building-small-a-r96.obj": "artist/kenney-city-builder/building-small-a.glb",
    "dense/mc-character-r96.obj": "artist/kenney-platformer-starter/character.glb",
    "dense/mc-key-r96.obj": "artist/kenney-platformer-kit/key.glb",
    "dense/mc-track-corner-r96.obj": "artist/kenney-racing/track-corner.glb",
}
#: artist files remeshed (isotropic, fine) before the tools reduce them, and tools per file
ARTIST_REMESHES, TOOLS_PER_REMESH = 24, 3
#: the tools, each ``(vertices, faces, target, rng) -> (vertices, faces)``; defined below
TOOLS: dict = {}


def artist_group(path: str, packs=()) -> str:
    """A Kenney kit folder, or a Quaternius pack (the name's prefix: one pack, one session;
    quaternius-more names it before ``__``, the older files take the longest of ``packs`` they
    start with)."""
    kit = path.split("/")[1]
    name = Path(path).name
    if kit == "quaternius-more":
        return "quaternius/" + name.split("__")[0]
    if kit != "quaternius":
        return kit
    known = [p for p in packs if name.startswith(p + "_")]
    if known:
        return "quaternius/" + max(known, key=len)
    m = re.match(r"(.*?pack(_[0-9])?)_", name) or re.match(r"([a-z]+_[a-z0-9]+)_", name)
    return "quaternius/" + m.group(1)


def _ms(v, f):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(v, np.float64), np.asarray(f, np.int32)))
    return ms


def _out(ms):
    m = ms.current_mesh()
    return m.vertex_matrix(), m.face_matrix()


def fs_quadric(v, f, target, rng):
    """fast-simplification's quadric decimation."""
    import fast_simplification

    if target >= len(f):
        return v, f
    return fast_simplification.simplify(
        np.asarray(v, np.float32), np.asarray(f, np.int32), target_reduction=1 - target / len(f)
    )


def ml_quadric(v, f, target, rng, **opts):
    """MeshLab's quadric edge collapse, its default options unless ``opts``."""
    ms = _ms(v, f)
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target), **opts)
    return _out(ms)


def ml_quadric_opts(v, f, target, rng):
    """MeshLab's quadric edge collapse with planar quadric, boundary and normal preservation
    and optimal placement each drawn at random (at least one off its default)."""
    while True:
        o = {k: bool(rng.integers(2)) for k in ("planarquadric", "preserveboundary")}
        o.update(preservenormal=bool(rng.integers(2)), optimalplacement=bool(rng.integers(2)))
        if o["planarquadric"] or o["preserveboundary"] or o["preservenormal"]:
            break
        if not o["optimalplacement"]:
            break
    return ml_quadric(v, f, target, rng, **o)


def _search(make, target, x):
    """The output of ``make(x)`` (a cell size: faces fall as its square grows) with about
    ``target`` faces: three secant steps on faces ~ x ** -2 from the first guess ``x``."""
    best = None
    for _ in range(3):
        v, f = make(x)
        if best is None or abs(len(f) - target) < abs(len(best[1]) - target):
            best = (v, f)
        if abs(len(f) - target) < 0.15 * target:
            break
        x *= float(np.sqrt(max(len(f), 1) / target))
    return best


def clustering(v, f, target, rng):
    """MeshLab's vertex clustering, its cell size searched for the target."""
    import pymeshlab

    def make(pct):
        ms = _ms(v, f)
        ms.meshing_decimation_clustering(threshold=pymeshlab.PercentageValue(pct))
        return _out(ms)

    return _search(make, target, 100 * _edge_for(v, f, target) / _diag(v))


def _edge_for(v, f, target):
    """The equilateral edge length that tiles the mesh's area with ``target`` triangles."""
    p = np.asarray(v, np.float64)[np.asarray(f, np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    return float(np.sqrt(4 * area / (np.sqrt(3) * target)))


def _diag(v):
    v = np.asarray(v, np.float64)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def isotropic(v, f, target, rng):
    """MeshLab's isotropic explicit remeshing at the edge length that gives about ``target``."""
    import pymeshlab

    ms = _ms(v, f)
    length = _edge_for(v, f, target)
    ms.meshing_isotropic_explicit_remeshing(
        iterations=int(rng.integers(3, 6)), targetlen=pymeshlab.PureValue(length)
    )
    return _out(ms)


def poisson(v, f, target, rng):
    """Screened Poisson reconstruction from the vertices and their normals, then quadric
    decimation to the target where it made more (a reconstructed scan as shipped)."""
    ms = _ms(v, f)
    ms.compute_normal_per_vertex()
    ms.generate_surface_reconstruction_screened_poisson(
        depth=int(rng.integers(5, 7 if target < 2000 else 8)), threads=1, preclean=True
    )
    pv, pf = _out(ms)
    return fs_quadric(pv, pf, target, rng)


def voxel_mc(v, f, target, rng):
    """MeshLab's uniform resampling (a distance field's marching cubes), the cell size searched
    for about twice the target, then quadric decimation to it half the time."""
    import pymeshlab

    def make(pct):
        ms = _ms(v, f)
        ms.generate_resampled_uniform_mesh(cellsize=pymeshlab.PercentageValue(pct))
        return _out(ms)

    aim = 2 * target if rng.integers(2) else target
    mv, mf = _search(make, aim, 100 * _edge_for(v, f, aim) / _diag(v))
    return fs_quadric(mv, mf, target, rng) if len(mf) > target else (mv, mf)


def mirrored(v, f, target, rng):
    """A quadric decimation's half left of the bounding box's mid-plane and its mirror image,
    welded on the plane: a sculpt made with symmetry on, a symmetrized scan."""
    dv, df = fs_quadric(v, f, target, rng)
    d = np.asarray(dv, np.float64).copy()
    g = np.asarray(df, np.int64)
    m = (d[:, 0].min() + d[:, 0].max()) / 2
    g = g[d[g, 0].mean(axis=1) <= m]
    d[:, 0] = np.minimum(d[:, 0], m)
    w = d.copy()
    w[:, 0] = 2 * m - w[:, 0]
    uniq, inv = np.unique(np.concatenate([d, w]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    h = np.concatenate([inv[g], inv[g[:, ::-1] + len(d)]])
    h = h[(h[:, 0] != h[:, 1]) & (h[:, 1] != h[:, 2]) & (h[:, 0] != h[:, 2])]
    return uniq, h


TOOLS.update(
    fs_quadric=fs_quadric,
    ml_quadric=ml_quadric,
    ml_quadric_opts=ml_quadric_opts,
    clustering=clustering,
    isotropic=isotropic,
    poisson=poisson,
    voxel_mc=voxel_mc,
    mirrored=mirrored,
)
#: tools that get a lighter copy of a big source (the rest read all of it, as a user would)
LIGHT = {"isotropic", "poisson", "voxel_mc", "clustering"}


def _seed(*parts) -> int:
    return zlib.crc32("/".join(map(str, (SEED, *parts))).encode())


#: tools that can work down the targets, each from the previous output (a decimation of a
#: decimation is one decimation to within the error's noise; it saves reading the whole scan)
CHAINED = {"fs_quadric", "ml_quadric", "ml_quadric_opts"}


def _job(job):
    """Make one source's meshes, by each of its tools at its targets, into the cache; their
    rows (the mesh made goes to ``meshes/<id>.npz``)."""
    cache, corpus, src, group, kind, tools, remesh_first = job
    raw = load_mesh(corpus / src)
    base = np.asarray(raw.vertices, np.float64), np.asarray(raw.faces, np.int64)
    rng = np.random.default_rng(_seed(src))
    targets = [int(t * rng.uniform(0.85, 1.0)) for t in TARGETS]
    if remesh_first:  # an artist file made dense, as a scan of it would be; 3 targets a tool
        base = isotropic(*base, 15000, rng)
    light = fs_quadric(*base, 20000, rng) if len(base[1]) > 20000 else base
    written = []
    for tool in tools:
        rng = np.random.default_rng(_seed(src, tool))
        aims = sorted(rng.choice(targets, 3, replace=False)) if remesh_first else targets
        v, f = light if tool not in CHAINED else base
        for target in sorted(aims, reverse=True):
            if target >= 0.9 * len(base[1]) and tool not in ("poisson", "voxel_mc", "isotropic"):
                continue
            name = f"{tool}__{src.replace('/', '_')}__{target}"
            path = cache / "meshes" / (name + ".npz")
            if path.exists():
                z = np.load(path)
                ov, of = z["v"], z["f"]
            else:
                try:
                    ov, of = TOOLS[tool](v, f, target, rng)
                except Exception as e:  # a tool failing on one source: reported, not fatal
                    print(f"  {name}: {type(e).__name__}: {e}", file=sys.stderr)
                    continue
                ov, of = np.asarray(ov, np.float64), np.asarray(of, np.int32)
                np.savez_compressed(path, v=ov, f=of)
            if tool in CHAINED:
                v, f = ov, of
            written.append(
                {
                    "id": name,
                    "group": group,
                    "kind": kind,
                    "tool": tool,
                    "target": target,
                    "src": src,
                }
            )
    print(f"  {src}: {len(written)} made", file=sys.stderr)
    return written


def jobs(corpus: Path, cache: Path) -> tuple[list, list]:
    """The corpus's rows (as they are) and the generation jobs, one per source."""
    with open(corpus / "labels.csv") as fh:
        labels = {r["path"]: r["kind"].strip() for r in csv.DictReader(fh)}
    artist = sorted(p for p, k in labels.items() if k == "artist")
    packs = {Path(p).name.split("__")[0] for p in artist if "__" in p}
    rows = [
        {
            "id": p,
            "group": artist_group(p, packs),
            "kind": "artist",
            "tool": "",
            "target": 0,
            "src": p,
        }
        for p in artist
    ]
    out = []
    for p in sorted(p for p, k in labels.items() if k in ("scan", "dense")):
        if p in MC_SOURCE:
            group, kind = artist_group(MC_SOURCE[p], packs), "mc"
        else:
            group = "scan:" + SCAN_SOURCE.get(p, Path(p).stem)
            kind = "sculpt" if "sculpt" in p else "scan"
        rows.append({"id": p, "group": group, "kind": kind, "tool": "", "target": -1, "src": p})
        out.append((cache, corpus, p, group, kind, list(TOOLS), False))
    rng = np.random.default_rng(SEED)
    tools = sorted(TOOLS)
    for p in sorted(rng.choice(artist, ARTIST_REMESHES, replace=False)):
        picked = [str(t) for t in rng.choice(tools, TOOLS_PER_REMESH, replace=False)]
        out.append((cache, corpus, p, artist_group(p, packs), "remesh", picked, True))
    # the slow sources first, so that two processes end together
    out.sort(key=lambda j: -(corpus / j[2]).stat().st_size * (1 + 3 * j[6]))
    return rows, out


def code_hash() -> str:
    """A hash of the code that measures: a change re-measures everything."""
    h = hashlib.sha256()
    for name in ("metrics.py", "quality.py", "quantize.py", "_quality.c", "_mesh.c"):
        h.update((ROOT / "bptdata" / name).read_bytes())
    return h.hexdigest()[:12]


def measured(v, f) -> dict | None:
    """The metrics ingest would store for this mesh (its preprocessing and measures)."""
    q = preprocess(np.asarray(v, np.float64), np.asarray(f, np.int64), 7, True)
    if len(q.faces) < 4:
        return None
    c = MetricsConfig()
    m = measure(
        q.vertices,
        q.faces,
        v,
        faces_raw=len(f),
        collapsed=q.collapsed,
        duplicate_faces=len(f) - q.collapsed - len(q.faces),
        decimate_fraction=c.decimate_fraction,
        decimate_min_faces=c.decimate_min_faces,
        decimate_max_edge_cv=c.decimate_max_edge_cv,
        score=False,
    )
    m["num_faces"], m["num_vertices"] = len(q.faces), len(q.vertices)
    return m


def _measure(job):
    row, corpus, cache = job
    if row["target"] in (0, -1):
        raw = load_mesh(corpus / row["src"])
        v, f = raw.vertices, raw.faces
    else:
        z = np.load(cache / "meshes" / (row["id"] + ".npz"))
        v, f = z["v"], z["f"]
    m = measured(v, f)
    return row["id"], m


def _cached(job) -> list[dict]:
    """The rows of the meshes ``job`` has already made (in the cache)."""
    cache, _, src, group, kind, tools, _ = job
    out = []
    for tool in tools:
        for path in sorted((cache / "meshes").glob(f"{tool}__{src.replace('/', '_')}__*.npz")):
            target = int(path.stem.rsplit("__", 1)[1])
            out.append(
                {
                    "id": path.stem,
                    "group": group,
                    "kind": kind,
                    "tool": tool,
                    "target": target,
                    "src": src,
                }
            )
    return out


def samples(corpus: Path, cache: Path, procs: int = 2, make: bool = True) -> list[dict]:
    """Every sample's metrics with ``label``, ``group``, ``kind``, ``tool``, ``target``, ``id``;
    made and measured where the cache lacks them (``make=False``: only those already made)."""
    (cache / "meshes").mkdir(parents=True, exist_ok=True)
    rows, todo = jobs(corpus, cache)
    if make:
        with Pool(procs) as pool:
            for made in pool.imap_unordered(_job, todo):
                rows.extend(made)
    else:
        rows.extend(r for job in todo for r in _cached(job))
    rows.sort(key=lambda r: r["id"])
    feats = cache / f"features-{code_hash()}.json"
    known = json.loads(feats.read_text()) if feats.exists() else {}
    need = [(r, corpus, cache) for r in rows if r["id"] not in known]
    with Pool(procs) as pool:
        for i, (key, m) in enumerate(pool.imap(_measure, need, chunksize=8)):
            known[key] = m
            if i % 200 == 199:
                print(f"  measured {i + 1}/{len(need)}", file=sys.stderr)
    if need:
        feats.write_text(json.dumps(known, default=float))
    out = []
    for r in rows:
        m = known[r["id"]]
        if m is not None:
            out.append({**m, **r, "label": int(r["kind"] == "artist")})
    return out


if __name__ == "__main__":
    c = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/work/cache-q")
    s = samples(ROOT.parent / "shared" / "corpus", c)
    print(len(s), "samples", sum(r["label"] for r in s), "artist")
