"""The quality model's data: artist files and the reduced scans made from ../shared/corpus.

Every artist file of labels.csv is a positive, in its group (a Kenney kit, a Quaternius pack:
the file name's prefix). The negatives are made as the world makes them, from the corpus's scan
and sculpt sources and from isotropic remeshes of a seeded sample of artist files, by the
reduction tools of scripts/quality_tools.py to face counts from 300 to 10,000; each negative belongs to
its source's group (a scan with every mesh derived from it; an artist remesh with its pack), so
that a group held out takes everything made from it along.
The generated positives of scripts/quality_primitives.py (kind ``generated``, label 1, a group
per primitive kind) are rows too; scripts/fit_quality.py trains on them and never validates them.

The meshes made are cached under ``--cache`` (outside the repository: ``meshes-<hash of the
making code>/*.npz``), so a second run only measures; :func:`samples` measures each with
bptdata's own preprocessing and measures and caches those too (``features-<hash of the
measuring code>-<hash of the making code>.json``), and gives each row the file evidence a real
file of its kind would carry (:func:`with_evidence`). Seeded, each source made in a fresh
process, each mesh stored in one order: the same corpus gives the same meshes, byte for byte,
and the same model. Used by scripts/fit_quality.py.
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
sys.path.insert(0, str(ROOT / "scripts"))

from quality_primitives import generated  # noqa: E402
from quality_tools import TOOLS, fs_quadric, isotropic  # noqa: E402

from bptdata.ingest.config import MetricsConfig  # noqa: E402
from bptdata.io.load import load_mesh  # noqa: E402
from bptdata.metrics import measure  # noqa: E402
from bptdata.quality_parts import part_metrics, sizeable_parts  # noqa: E402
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
#: the share of rows whose file evidence is removed; of the meshes made from scans, the share
#: that carry a textured scan's evidence, and of those the share in several texture pages
EVIDENCE_REMOVED, SCANNED_EXPORT, PAGES = 0.5, 0.5, 0.2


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
            path = meshes_dir(cache) / (name + ".npz")
            if path.exists():
                z = np.load(path)
                ov, of = z["v"], z["f"]
            else:
                try:
                    ov, of = TOOLS[tool](v, f, target, rng)
                except Exception as e:  # a tool failing on one source: reported, not fatal
                    print(f"  {name}: {type(e).__name__}: {e}", file=sys.stderr)
                    continue
                ov, of = canonical(ov, of)
                np.savez_compressed(path, v=ov, f=of.astype(np.int32))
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


def generated_rows(cache: Path) -> list[dict]:
    """The generated positives' rows (scripts/quality_primitives.py), their meshes written to
    the cache where it lacks them: kind ``generated``, a group per primitive kind."""
    rows = []
    # the generator's code in the names: a changed generator makes (and measures) new meshes
    code = hashlib.sha1((ROOT / "scripts" / "quality_primitives.py").read_bytes()).hexdigest()
    for name, kind, v, f in generated(SEED):
        name = name.replace("gen__", f"gen-{code[:8]}__")
        path = meshes_dir(cache) / (name + ".npz")
        if not path.exists():
            np.savez_compressed(path, v=v, f=f.astype(np.int32))
        rows.append(
            {
                "id": name,
                "group": "gen:" + kind,
                "kind": "generated",
                "tool": "",
                "target": len(f),
                "src": name,
            }
        )
    return rows


def tools_hash() -> str:
    """A hash of the code that makes the meshes: a change makes them anew (meshes an older
    script made, read back under the same names, would fit another model)."""
    h = hashlib.sha256()
    for name in ("quality_tools.py", "quality_data.py", "quality_primitives.py"):
        h.update((ROOT / "scripts" / name).read_bytes())
    return h.hexdigest()[:8]


def meshes_dir(cache: Path) -> Path:
    """Where the meshes this code makes are cached."""
    return cache / f"meshes-{tools_hash()}"


def canonical(v, f) -> tuple[np.ndarray, np.ndarray]:
    """A mesh in one order whatever order a tool gives (MeshLab's vertex clustering walks a
    hash table): vertices sorted, each face rotated to start at its smallest index (its
    orientation kept), faces sorted."""
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    order = np.lexsort(v.T[::-1])
    rank = np.empty(len(v), dtype=np.int64)
    rank[order] = np.arange(len(v))
    f = rank[f]
    k = np.argmin(f, axis=1)[:, None]
    f = np.take_along_axis(f, (k + np.arange(3)) % 3, axis=1)
    return v[order], f[np.lexsort(f.T[::-1])]


def code_hash() -> str:
    """A hash of the code that measures: a change re-measures everything."""
    h = hashlib.sha256()
    for name in (
        "metrics.py",
        "quality.py",
        "quality_topology.py",
        "quality_local.py",
        "quantize.py",
        "_quality.c",
        "_mesh.c",
        "io/scene.py",
        "quality_parts.py",
    ):
        h.update((ROOT / "bptdata" / name).read_bytes())
    return h.hexdigest()[:12]


def measured(v, f, mesh_nodes: int = 0, materials: int = 0) -> dict | None:
    """The metrics ingest would store for this mesh (its preprocessing and measures; the file's
    evidence as given), and in ``parts`` its sizeable parts' (each measured alone)."""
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
        mesh_nodes=mesh_nodes,
        materials=materials,
    )
    m["num_faces"], m["num_vertices"] = len(q.faces), len(q.vertices)
    # each sizeable part measured alone, as ingest scores it (bptdata.quality_parts)
    parts = (part_metrics(v, pf, 7) for pf in sizeable_parts(v, f, q.vertices, q.faces, 7))
    m["parts"] = [p for p in parts if p]
    return m


def _measure(job):
    row, corpus, cache = job
    if row["target"] in (0, -1):
        raw = load_mesh(corpus / row["src"])
        return row["id"], measured(raw.vertices, raw.faces, raw.mesh_nodes, raw.materials)
    z = np.load(meshes_dir(cache) / (row["id"] + ".npz"))
    return row["id"], measured(z["v"], z["f"])


def _cached(job) -> list[dict]:
    """The rows of the meshes ``job`` has already made (in the cache)."""
    cache, _, src, group, kind, tools, _ = job
    out = []
    for tool in tools:
        for path in sorted(meshes_dir(cache).glob(f"{tool}__{src.replace('/', '_')}__*.npz")):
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
    meshes_dir(cache).mkdir(parents=True, exist_ok=True)
    rows, todo = jobs(corpus, cache)
    rows.extend(generated_rows(cache))
    if make:
        # a fresh process per source: in a reused one, MeshLab's quadric collapse gave other
        # meshes (17 of 1,197) depending on the sources that process had made before
        with Pool(procs, maxtasksperchild=1) as pool:
            for made in pool.imap_unordered(_job, todo):
                rows.extend(made)
    else:
        rows.extend(r for job in todo for r in _cached(job))
    rows.sort(key=lambda r: r["id"])
    feats = cache / f"features-{code_hash()}-{tools_hash()}.json"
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
            out.append({**m, **r, "label": int(r["kind"] in ("artist", "generated"))})
    return with_evidence(out)


def with_evidence(rows: list[dict]) -> list[dict]:
    """Each row's file evidence (``mesh_nodes``, ``materials``) as the world would give it.

    A corpus file keeps its own. A mesh made from a source carries the source file's (an
    artist remesh its artist file's), or, for a scan or sculpt source, with SCANNED_EXPORT
    chance what a textured scan's export carries: one mesh and one material, or with PAGES
    chance several texture pages (2 to 8 materials, as many meshes or one). Then every row,
    artist or not, loses its evidence with EVIDENCE_REMOVED chance (a format without it), so
    that having evidence is not the label. Seeded by the row's id.
    """
    own = {r["src"]: (r["mesh_nodes"], r["materials"]) for r in rows if r["target"] in (0, -1)}
    for r in rows:
        rng = np.random.default_rng(_seed("evidence", r["id"]))
        if r["target"] not in (0, -1):
            nodes, mats = own.get(r["src"], (0, 0))
            if r["group"].startswith("scan:") and rng.random() < SCANNED_EXPORT:
                mats = int(rng.integers(2, 9)) if rng.random() < PAGES else 1
                nodes = mats if rng.random() < 0.5 else 1
            r["mesh_nodes"], r["materials"] = nodes, mats
        if rng.random() < EVIDENCE_REMOVED:
            r["mesh_nodes"] = r["materials"] = 0
    return rows


if __name__ == "__main__":
    c = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/work/cache-q")
    s = samples(ROOT.parent / "shared" / "corpus", c)
    print(len(s), "samples", sum(r["label"] for r in s), "artist")
