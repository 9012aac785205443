"""A generated corpus and the whole chain on it: what ``bptdata demo`` (and ``make demo``) runs.

:func:`generate_corpus` writes, from a seed and without any download:

- ``artist/``: low-poly assets composed from trimesh primitives (chairs, tables, lamps, towers,
  rockets, ...), half as GLB scenes with one node per part (with node transforms), half as OBJ;
  one exact duplicate under another name;
- ``scan/``: what scans and iso-surface extraction look like to the filters: dense, uniform,
  noisy closed surfaces (a displaced icosphere of 20k faces), and voxel iso-surfaces whose vertices
  all lie on a regular lattice (the staircase of raw marching cubes);
- ``broken/``: random bytes named ``.obj``, an empty ``.ply``, a truncated ``.glb`` and a text
  file, which ingest must reject with a reason, not crash on.

``labels.csv`` (path, kind) lists every file with its kind, like ``../shared/corpus``.
:func:`run_demo` then runs ingest, tokenize, stats with its HTML report, a short CPU training
run, sampling and evaluation, on that corpus.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from trimesh import creation
from trimesh import transformations as tf

Part = tuple[str, trimesh.Trimesh, np.ndarray]  # (node name, mesh in local frame, 4x4 transform)


# ------------------------------------------------------------------ artist-like assets


def _at(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    return tf.translation_matrix([x, y, z])


def _rot(angle: float, axis=(0, 0, 1), at=(0.0, 0.0, 0.0)) -> np.ndarray:
    return tf.translation_matrix(at) @ tf.rotation_matrix(angle, axis)


def _chair(rng: np.random.Generator) -> list[Part]:
    w, d, h = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.5)
    t = rng.uniform(0.03, 0.06)
    round_legs = rng.random() < 0.5
    parts: list[Part] = [("seat", creation.box([w, d, t]), _at(0, 0, h))]
    for i, (sx, sy) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)]):
        x, y = sx * (w / 2 - t), sy * (d / 2 - t)
        leg = (
            creation.cylinder(t / 2, h, sections=int(rng.integers(6, 10)))
            if round_legs
            else creation.box([t, t, h])
        )
        parts.append((f"leg{i}", leg, _at(x, y, h / 2)))
    back_h = rng.uniform(0.35, 0.6)
    if rng.random() < 0.5:
        parts.append(("back", creation.box([w, t, back_h]), _at(0, d / 2 - t / 2, h + back_h / 2)))
    else:
        k = int(rng.integers(3, 6))
        for i in range(k):
            x = -w / 2 + t + i * (w - 2 * t) / (k - 1)
            parts.append(
                (f"slat{i}", creation.box([t, t, back_h]), _at(x, d / 2 - t / 2, h + back_h / 2))
            )
        parts.append(("rail", creation.box([w, t, t]), _at(0, d / 2 - t / 2, h + back_h)))
    return parts


def _table(rng: np.random.Generator) -> list[Part]:
    h = rng.uniform(0.6, 0.8)
    t = rng.uniform(0.03, 0.06)
    if rng.random() < 0.5:  # round top on a pedestal
        r = rng.uniform(0.4, 0.7)
        n = int(rng.integers(12, 24))
        return [
            ("top", creation.cylinder(r, t, sections=n), _at(0, 0, h)),
            ("stem", creation.cylinder(0.05, h, sections=8), _at(0, 0, h / 2)),
            ("foot", creation.cone(r * 0.5, 0.12, sections=n), _at(0, 0, 0)),
        ]
    w, d = rng.uniform(0.8, 1.6), rng.uniform(0.5, 0.9)
    parts: list[Part] = [("top", creation.box([w, d, t]), _at(0, 0, h))]
    for i, (sx, sy) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)]):
        parts.append(
            (
                f"leg{i}",
                creation.box([0.06, 0.06, h]),
                _at(sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), h / 2),
            )
        )
    return parts


def _lamp(rng: np.random.Generator) -> list[Part]:
    n = int(rng.integers(8, 20))
    pole = rng.uniform(0.8, 1.6)
    shade_r = rng.uniform(0.15, 0.3)
    return [
        ("base", creation.cylinder(rng.uniform(0.12, 0.2), 0.04, sections=n), _at(0, 0, 0.02)),
        ("pole", creation.cylinder(0.015, pole, sections=6), _at(0, 0, pole / 2)),
        (
            "shade",
            creation.cone(shade_r, rng.uniform(0.2, 0.35), sections=n),
            _at(0, 0, pole - 0.1),
        ),
        ("bulb", creation.icosphere(subdivisions=1, radius=0.05), _at(0, 0, pole - 0.08)),
    ]


def _tower(rng: np.random.Generator) -> list[Part]:
    parts: list[Part] = []
    z = 0.0
    r = rng.uniform(0.4, 0.6)
    square = rng.random() < 0.5
    for i in range(int(rng.integers(2, 5))):
        h = rng.uniform(0.5, 1.0)
        mesh = (
            creation.box([2 * r, 2 * r, h])
            if square
            else creation.cylinder(r, h, sections=int(rng.integers(6, 14)))
        )
        parts.append((f"floor{i}", mesh, _at(0, 0, z + h / 2)))
        z += h
        parts.append((f"ledge{i}", creation.box([2.2 * r, 2.2 * r, 0.05]), _at(0, 0, z)))
        r *= rng.uniform(0.7, 0.9)
    roof = creation.cone(r * 1.3, rng.uniform(0.4, 0.9), sections=4 if square else 12)
    parts.append(("roof", roof, _rot(np.pi / 4 if square else 0.0, at=(0, 0, z))))
    return parts


def _rocket(rng: np.random.Generator) -> list[Part]:
    n = int(rng.integers(8, 16))
    r, h = rng.uniform(0.15, 0.3), rng.uniform(1.0, 2.0)
    parts: list[Part] = [
        ("body", creation.cylinder(r, h, sections=n), _at(0, 0, h / 2 + 0.2)),
        ("nose", creation.cone(r, rng.uniform(0.3, 0.6), sections=n), _at(0, 0, h + 0.2)),
        (
            "nozzle",
            creation.cone(r * 0.7, 0.25, sections=n),
            _rot(np.pi, (1, 0, 0), at=(0, 0, 0.22)),
        ),
    ]
    k = int(rng.integers(3, 5))
    for i in range(k):
        a = 2 * np.pi * i / k
        fin = creation.box([0.02, r * 1.2, 0.4])
        parts.append((f"fin{i}", fin, _rot(a, at=(0, 0, 0)) @ _at(0, r + r * 0.5, 0.35)))
    return parts


def _tree(rng: np.random.Generator) -> list[Part]:
    trunk = rng.uniform(0.4, 0.8)
    parts: list[Part] = [
        ("trunk", creation.cylinder(0.06, trunk, sections=7), _at(0, 0, trunk / 2))
    ]
    if rng.random() < 0.5:
        z, r = trunk * 0.8, rng.uniform(0.4, 0.6)
        for i in range(int(rng.integers(2, 4))):
            h = r * 1.4
            parts.append(
                (f"crown{i}", creation.cone(r, h, sections=int(rng.integers(7, 12))), _at(0, 0, z))
            )
            z += h * 0.5
            r *= 0.75
    else:
        parts.append(
            (
                "crown",
                creation.icosphere(subdivisions=1, radius=rng.uniform(0.3, 0.5)),
                _at(0, 0, trunk + 0.25),
            )
        )
    return parts


def _house(rng: np.random.Generator) -> list[Part]:
    w, d, h = rng.uniform(1.0, 2.0), rng.uniform(1.0, 1.6), rng.uniform(0.8, 1.2)
    # a 4-sided cone turned 45 degrees is a pyramid; stretch it over the walls
    roof = creation.cone(1.0, rng.uniform(0.5, 0.9), sections=4)
    roof.apply_transform(tf.rotation_matrix(np.pi / 4, (0, 0, 1)))
    roof.apply_transform(np.diag([w / np.sqrt(2) * 1.1, d / np.sqrt(2) * 1.1, 1.0, 1.0]))
    return [
        ("walls", creation.box([w, d, h]), _at(0, 0, h / 2)),
        ("roof", roof, _at(0, 0, h)),
        ("chimney", creation.box([0.15, 0.15, 0.5]), _at(w / 4, 0, h + 0.3)),
        ("door", creation.box([0.3, 0.04, 0.55]), _at(0, -d / 2 - 0.02, 0.275)),
    ]


def _snowman(rng: np.random.Generator) -> list[Part]:
    r0 = rng.uniform(0.35, 0.5)
    r1, r2 = r0 * 0.7, r0 * 0.45
    z1, z2 = 2 * r0 + r1 * 0.8, 2 * r0 + 2 * r1 + r2 * 0.6
    rings, segments = int(rng.integers(6, 10)), int(rng.integers(8, 14))

    def ball(r):  # low-poly UV spheres (pole fans, long and short edges), as modellers make them
        return creation.uv_sphere(radius=r, count=[rings, segments])

    return [
        ("bottom", ball(r0), _at(0, 0, r0)),
        ("middle", ball(r1), _at(0, 0, z1)),
        ("head", creation.icosphere(subdivisions=1, radius=r2), _at(0, 0, z2)),
        ("nose", creation.cone(0.04, 0.2, sections=6), _rot(np.pi / 2, (1, 0, 0), at=(0, -r2, z2))),
        ("hat", creation.cylinder(r2 * 0.6, r2, sections=10), _at(0, 0, z2 + r2 * 1.3)),
    ]


def _dumbbell(rng: np.random.Generator) -> list[Part]:
    length = rng.uniform(0.6, 1.0)
    r = rng.uniform(0.15, 0.25)
    n = int(rng.integers(6, 12))
    side = _rot(np.pi / 2, (0, 1, 0))
    return [
        ("bar", creation.capsule(height=length, radius=0.04, count=[6, 6]), side),
        ("left", creation.cylinder(r, 0.12, sections=n), _at(-length / 2, 0, 0) @ side),
        ("right", creation.cylinder(r, 0.12, sections=n), _at(length / 2, 0, 0) @ side),
    ]


def _mushroom(rng: np.random.Generator) -> list[Part]:
    h = rng.uniform(0.3, 0.6)
    cap = creation.uv_sphere(radius=rng.uniform(0.3, 0.5), count=[8, int(rng.integers(8, 14))])
    cap.apply_transform(np.diag([1.0, 1.0, 0.5, 1.0]))
    return [
        ("stem", creation.capsule(height=h, radius=0.08, count=[6, 6]), _at(0, 0, h / 2 + 0.08)),
        ("cap", cap, _at(0, 0, h + 0.1)),
    ]


def _bench(rng: np.random.Generator) -> list[Part]:
    w = rng.uniform(1.2, 2.0)
    parts: list[Part] = []
    for i in range(int(rng.integers(3, 5))):
        parts.append((f"plank{i}", creation.box([w, 0.09, 0.03]), _at(0, -0.15 + i * 0.1, 0.45)))
    for i, x in enumerate([-w / 2 + 0.1, w / 2 - 0.1]):
        parts.append((f"side{i}", creation.box([0.05, 0.4, 0.45]), _at(x, 0, 0.225)))
    return parts


#: builders of artist-like assets, by kind
BUILDERS: dict[str, Callable[[np.random.Generator], list[Part]]] = {
    "chair": _chair,
    "table": _table,
    "lamp": _lamp,
    "tower": _tower,
    "rocket": _rocket,
    "tree": _tree,
    "house": _house,
    "snowman": _snowman,
    "dumbbell": _dumbbell,
    "mushroom": _mushroom,
    "bench": _bench,
}


def build_asset(kind: str, seed: int) -> list[Part]:
    """The parts of one artist-like asset of ``kind`` (a key of :data:`BUILDERS`), from ``seed``."""
    return BUILDERS[kind](np.random.default_rng(seed))


def parts_to_scene(parts: list[Part]) -> trimesh.Scene:
    """A scene with one named node per part, each with its transform."""
    scene = trimesh.Scene()
    for name, mesh, transform in parts:
        scene.add_geometry(mesh, node_name=name, geom_name=name, transform=transform)
    return scene


def parts_to_mesh(parts: list[Part]) -> trimesh.Trimesh:
    """All parts transformed and concatenated into one mesh (no vertex merging)."""
    meshes = []
    for _, mesh, transform in parts:
        m = mesh.copy()
        m.apply_transform(transform)
        meshes.append(m)
    return trimesh.util.concatenate(meshes)


# ------------------------------------------------------------------ scan-like meshes


def noisy_scan(seed: int, subdivisions: int = 5, noise: float = 0.004) -> trimesh.Trimesh:
    """A dense, uniform, noisy closed surface: what a 3D scan looks like to the filters.

    An icosphere (``subdivisions=5``: 20480 faces of near-equal size) displaced radially by a few
    random low-frequency bumps, stretched, plus Gaussian noise of ``noise`` (in units of the
    radius) per vertex.

    Returns
    -------
    trimesh.Trimesh
        (V, 3) float vertices, (F, 3) faces.
    """
    rng = np.random.default_rng(seed)
    sphere = creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(sphere.vertices, dtype=np.float64)
    r = np.ones(len(v))
    for _ in range(6):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        r += rng.uniform(0.05, 0.25) * np.exp(-((1 - v @ d) * rng.uniform(2, 8)))
    v = v * r[:, None] * rng.uniform(0.6, 1.4, 3)
    v += rng.normal(scale=noise, size=v.shape)
    return trimesh.Trimesh(v, sphere.faces, process=False)


def lattice_surface(seed: int, grid: int = 40) -> trimesh.Trimesh:
    """The boundary of a voxelized implicit blob: every vertex on a regular lattice.

    The zero set of a sum of random Gaussian blobs is voxelized on a ``grid`` ^ 3 lattice and the
    faces between inside and outside voxels become two triangles each, outward-facing: the
    staircase surface raw marching cubes and voxel remeshes leave.

    Returns
    -------
    trimesh.Trimesh
        (V, 3) float vertices on the lattice, (F, 3) faces, closed and consistently oriented.
    """
    rng = np.random.default_rng(seed)
    ax = np.linspace(-1, 1, grid)
    x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
    field_ = np.zeros_like(x)
    for _ in range(int(rng.integers(3, 6))):
        c = rng.uniform(-0.4, 0.4, 3)
        s = rng.uniform(0.25, 0.45)
        field_ += np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) / (2 * s * s))
    inside = np.zeros((grid + 2,) * 3, dtype=bool)
    inside[1:-1, 1:-1, 1:-1] = field_ > 0.5
    quads = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        lo = np.take(inside, range(grid + 1), axis=a)
        hi = np.take(inside, range(1, grid + 2), axis=a)
        for outward, mask in ((1, lo & ~hi), (-1, hi & ~lo)):
            idx = np.argwhere(mask)  # voxel (lower side) index; the face is at idx[a] + 1
            if not len(idx):
                continue
            base = idx.copy()
            base[:, a] += 1
            eb = np.zeros(3, int)
            ec = np.zeros(3, int)
            eb[b] = 1
            ec[c] = 1
            corners = [base, base + eb, base + eb + ec, base + ec]  # counter-clockwise about +a
            if outward < 0:
                corners = corners[::-1]
            quads.append(np.stack(corners, axis=1))
    q = np.concatenate(quads)  # (Q, 4, 3) lattice points
    points, inverse = np.unique(q.reshape(-1, 3), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1, 4)
    faces = np.concatenate([inverse[:, [0, 1, 2]], inverse[:, [0, 2, 3]]])
    return trimesh.Trimesh(points.astype(np.float64) / grid, faces, process=False)


# ------------------------------------------------------------------ the corpus


@dataclass
class DemoCorpus:
    """What :func:`generate_corpus` wrote: paths relative to ``root``, by kind."""

    root: Path
    artist: list[str] = field(default_factory=list)
    duplicate: list[str] = field(default_factory=list)
    scan: list[str] = field(default_factory=list)
    broken: list[str] = field(default_factory=list)

    def labels(self) -> dict[str, str]:
        """Path -> kind for every file."""
        out = {}
        for kind in ("artist", "duplicate", "scan", "broken"):
            out.update({p: kind for p in getattr(self, kind)})
        return dict(sorted(out.items()))


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def generate_corpus(
    out_dir: str | os.PathLike, seed: int = 0, artist: int = 33, scans: int = 6
) -> DemoCorpus:
    """Write a small mixed corpus of mesh files into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        Folder to fill (created; files of the same names are overwritten).
    seed : int
        Every shape, size and choice derives from it; the same seed writes the same files.
    artist : int
        Number of artist-like assets (cycling through :data:`BUILDERS`; even ones GLB scenes
        with a node per part, odd ones single-mesh OBJ).
    scans : int
        Number of scan-like meshes (alternately a noisy dense surface, as PLY or OBJ, and a
        lattice iso-surface as PLY).

    Returns
    -------
    DemoCorpus
        The relative paths written, by kind; ``labels.csv`` in ``out_dir`` lists them too.

    Example
    -------
    >>> corpus = generate_corpus("demo/corpus", seed=0)  # doctest: +SKIP
    >>> len(corpus.artist), len(corpus.scan), len(corpus.broken)  # doctest: +SKIP
    (33, 6, 4)
    """
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    corpus = DemoCorpus(root)
    kinds = list(BUILDERS)
    first_glb: bytes | None = None
    for i in range(artist):
        kind = kinds[i % len(kinds)]
        parts = build_asset(kind, seed * 1000 + i)
        if i % 2 == 0:
            rel = f"artist/{kind}-{i:02d}.glb"
            data = parts_to_scene(parts).export(file_type="glb")
            first_glb = first_glb or data
        else:
            rel = f"artist/{kind}-{i:02d}.obj"
            data = parts_to_mesh(parts).export(file_type="obj", include_normals=False).encode()
        _write(root / rel, data)
        corpus.artist.append(rel)
    if corpus.artist:  # the same bytes under another name: dedup's job
        rel = "artist/copies/" + Path(corpus.artist[0]).name
        _write(root / rel, (root / corpus.artist[0]).read_bytes())
        corpus.duplicate.append(rel)
    for j in range(scans):
        s = seed * 1000 + 500 + j
        if j % 2 == 0:
            mesh, ext = noisy_scan(s), ("ply" if j % 4 == 0 else "obj")
            rel = f"scan/scan-{j:02d}.{ext}"
        else:
            mesh, ext = lattice_surface(s), "ply"
            rel = f"scan/isosurface-{j:02d}.{ext}"
        data = mesh.export(file_type=ext)
        _write(root / rel, data if isinstance(data, bytes) else data.encode())
        corpus.scan.append(rel)
    rng = np.random.default_rng(seed + 7)
    broken = {
        "broken/noise.obj": rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(),
        "broken/empty.ply": b"",
        "broken/truncated.glb": (first_glb or b"glTF")[: max(4, len(first_glb or b"") // 2)],
        "broken/notes.txt": b"not a mesh: ingest records it as unsupported\n",
    }
    for rel, data in broken.items():
        _write(root / rel, data)
        corpus.broken.append(rel)
    with open(root / "labels.csv", "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["path", "kind"])
        w.writerows(corpus.labels().items())
    return corpus


# ------------------------------------------------------------------ the whole chain

#: marker file that says a folder was written by :func:`run_demo` (so a re-run may replace it)
DEMO_MARKER = "DEMO.json"
#: the demo's model config; its context bounds the token length tokenize keeps
DEMO_CONFIG = "tiny"
#: changes to the tiny config's [train] table for a run of about a minute on 2 CPU cores
DEMO_TRAIN = {"batch_tokens": 2048, "warmup_steps": 10, "log_every": 10}


class StageUnavailable(Exception):
    """A stage this version of bptdata does not have (or whose extra is not installed)."""


@dataclass
class StageResult:
    """One stage of the demo: where its output went, what it said, how long it took."""

    stage: str
    output: str | None
    summary: str
    seconds: float
    ran: bool = True


def _clear_previous(out: Path) -> None:
    """Let ``run_demo`` write into ``out``: new, empty, or an earlier demo's (its outputs go)."""
    import json
    import shutil

    if not out.exists() or not any(out.iterdir()):
        return
    marker = out / DEMO_MARKER
    if not marker.exists():
        raise FileExistsError(
            f"{out}: exists and was not written by bptdata demo; pick another --out or empty it"
        )
    for name in json.loads(marker.read_text()).get("outputs", []):
        target = out / name
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()


def _need(module: str, hint: str):
    import importlib

    try:
        return importlib.import_module(f"bptdata.{module}")
    except ModuleNotFoundError as exc:
        if exc.name in (f"bptdata.{module}", "torch", "ray"):
            raise StageUnavailable(f"{hint} ({exc.name} is not installed)") from exc
        raise


def _max_len_for(config: str) -> int:
    """Longest token stream the model of ``config`` trains on (BOS and EOS take two places)."""
    train = _need("train.config", "training needs the train extra: pip install 'bptdata[train]'")
    mcfg, _ = train.load_config(config)
    return int(mcfg.block_size) - 2


def _demo_config() -> dict:
    """The tiny config as a dict, with :data:`DEMO_TRAIN` applied."""
    import tomllib

    from .train.config import CONFIG_DIR

    with open(CONFIG_DIR / f"{DEMO_CONFIG}.toml", "rb") as fh:
        config = tomllib.load(fh)
    config.setdefault("train", {}).update(DEMO_TRAIN)
    return config


def run_demo(
    out_dir: str | os.PathLike = "demo-out",
    *,
    seed: int = 0,
    workers: int | None = None,
    engine: str = "local",
    address: str | None = None,
    train_steps: int = 60,
    num_points: int = 50_000,
    samples: int = 2,
    max_tokens: int | None = None,
    log: Callable[[str], None] | None = None,
) -> list[StageResult]:
    """Generate a corpus and run the whole chain on it; return one :class:`StageResult` per stage.

    Writes into ``out_dir``: ``corpus/`` (:func:`generate_corpus`), ``meshes/`` (ingest with the
    default preset), ``train/`` (tokenize, sequences up to the tiny model's context),
    ``report-meshes/`` and ``report-train/`` (stats HTML reports: open ``index.html``), ``run/``
    (a short CPU training run of the tiny config), ``samples/`` (meshes sampled from the point
    clouds of a few corpus assets) and ``eval.json`` (their Chamfer and Hausdorff distances).
    A stage this installation lacks is reported as skipped, with the reason.

    Parameters
    ----------
    out_dir : path-like
        Output folder: new, empty, or written by an earlier demo (its outputs are replaced).
    seed : int
        Seed of the corpus and of sampling.
    workers : int, optional
        Workers of ingest and tokenize; all CPUs by default.
    engine, address : str
        ``"local"`` or ``"ray"`` for ingest and tokenize (see :func:`bptdata.engine.run_units`).
    train_steps : int
        Optimizer steps of the training run (about a minute on 2 CPU cores at the default).
    num_points : int
        Surface points stored per training mesh (paper: 50000).
    samples : int
        Corpus assets whose point clouds are sampled back into meshes.
    max_tokens : int, optional
        Longest sampled stream; the model's context by default.
    log : callable, optional
        Where progress lines go; ``print`` by default.

    Raises
    ------
    FileExistsError
        When ``out_dir`` holds files that an earlier demo did not write.

    Example
    -------
    >>> for r in run_demo("demo-out"):  # doctest: +SKIP
    ...     print(r.stage, r.output)
    """
    import json
    import time

    say = log or print
    out = Path(out_dir)
    _clear_previous(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = workers or os.cpu_count() or 1
    results: list[StageResult] = []
    written: set[str] = set()

    def run(stage: str, fn: Callable[[], tuple[Path | None, str]]) -> bool:
        t0 = time.perf_counter()
        try:
            output, summary = fn()
            ran = True
        except StageUnavailable as exc:
            output, summary, ran = None, f"skipped: {exc}", False
        r = StageResult(
            stage, None if output is None else str(output), summary, time.perf_counter() - t0, ran
        )
        results.append(r)
        if output is not None:
            written.add(Path(output).relative_to(out).parts[0])
        (out / DEMO_MARKER).write_text(
            json.dumps({"seed": seed, "outputs": sorted(written)}, indent=2) + "\n"
        )
        where = f"  -> {output}" if output is not None else ""
        say(f"[demo] {stage}: {summary} ({r.seconds:.1f} s){where}")
        return ran

    corpus_dir, meshes, train_dir = out / "corpus", out / "meshes", out / "train"
    run_dir, samples_dir = out / "run", out / "samples"
    state: dict = {}

    def corpus_stage():
        c = generate_corpus(corpus_dir, seed=seed)
        state["corpus"] = c
        return c.root, (
            f"{len(c.artist)} artist-like, {len(c.duplicate)} duplicate, {len(c.scan)} "
            f"scan-like and {len(c.broken)} broken files (labels.csv)"
        )

    def ingest_stage():
        ingest = _need("ingest.stage", "bptdata ingest is not in this version")
        m = ingest.ingest([corpus_dir], meshes, workers=workers, engine=engine, address=address)
        c = m["counts"]
        reasons = ", ".join(f"{k} {v}" for k, v in c["reasons"].items())
        return (
            meshes,
            f"{c['discovered']} files: {c['kept']} kept, {c['rejected']} rejected ({reasons})",
        )

    def tokenize_stage():
        from .tokenize import tokenize_dataset

        try:
            max_len = _max_len_for(DEMO_CONFIG)
        except StageUnavailable:
            max_len = 9600
        m = tokenize_dataset(
            meshes,
            train_dir,
            max_len=max_len,
            num_points=num_points,
            workers=workers,
            engine=engine,
            address=address,
            shard_rows=16,
        )
        c = m["counts"]
        return train_dir, (
            f"{c['kept']} training sequences (up to {max_len} tokens), {c['rejected']} rejected"
        )

    def stats_stage(dataset: Path, report: Path):
        stats = _need("stats.compute", "bptdata stats is not in this version")
        reporting = _need("stats.report", "the stats HTML report is not in this version")
        result = stats.compute_stats(dataset, samples=12, seed=seed)
        index = reporting.write_report(result, report)
        return report, f"report {index}"

    def train_stage():
        train = _need("train.loop", "training needs the train extra: pip install 'bptdata[train]'")
        config = _demo_config()
        r = train.train(
            train_dir,
            run_dir,
            config=config,
            max_steps=train_steps,
            device="cpu",
            log=lambda s: say(f"  {s}"),
        )
        losses = r["losses"]
        first, last = (losses[0], losses[-1]) if losses else (float("nan"), float("nan"))
        return run_dir, f"{r['step']} steps, loss {first:.2f} -> {last:.2f}, {r['checkpoint']}"

    def sample_stage():
        sampling = _need(
            "train.sampler", "sampling needs the train extra: pip install 'bptdata[train]'"
        )
        inputs = [corpus_dir / p for p in state["corpus"].artist[:samples]]
        rows = sampling.sample(
            run_dir,
            inputs,
            samples_dir,
            seed=seed,
            max_tokens=max_tokens,
            log=lambda s: say(f"  {s}"),
        )
        ok = [r for r in rows if r.get("output")]
        faces = ", ".join(str(r.get("faces")) for r in ok)
        return samples_dir, f"{len(ok)} of {len(rows)} sampled meshes decoded (faces: {faces})"

    def eval_stage():
        evaluate = _need("train.eval", "bptdata eval is not in this version")
        ref = out / "samples-reference"
        ref.mkdir(exist_ok=True)
        for p in state["corpus"].artist[:samples]:
            src = corpus_dir / p
            (ref / src.name).write_bytes(src.read_bytes())
        res = evaluate.evaluate(samples_dir, ref)
        (out / "eval.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
        return out / "eval.json", _eval_summary(res)

    run("corpus", corpus_stage)
    if run("ingest", ingest_stage):
        run("stats (meshes)", lambda: stats_stage(meshes, out / "report-meshes"))
        run("tokenize", tokenize_stage)
        run("stats (train)", lambda: stats_stage(train_dir, out / "report-train"))
        if run("train", train_stage):
            if run("sample", sample_stage):
                run("eval", eval_stage)
    return results


def _eval_summary(res) -> str:
    if isinstance(res, dict):
        keys = [k for k in ("chamfer", "hausdorff", "mean_chamfer", "mean_hausdorff") if k in res]
        if keys:
            return ", ".join(f"{k} {res[k]:.4f}" for k in keys)
    return "distances written"


def render_results(results: list[StageResult]) -> str:
    """The demo's closing table: stage, seconds, where its output went."""
    lines = [f"{'stage':<16} {'seconds':>8}  output", "-" * 72]
    for r in results:
        lines.append(f"{r.stage:<16} {r.seconds:>8.1f}  {r.output or r.summary}")
    return "\n".join(lines)
