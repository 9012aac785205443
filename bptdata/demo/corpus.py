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
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from trimesh import creation

from .shapes import BUILDERS, build_asset, parts_to_mesh, parts_to_scene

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
