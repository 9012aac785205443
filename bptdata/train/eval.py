"""Chamfer and Hausdorff distances between generated meshes and their references.

As in the paper's metrics (section 5): points sampled uniformly on both surfaces (1024 by
default), both meshes first normalized as training data is (bounding box centred, largest extent
scaled to 2 x 0.95). Files are matched by name: ``<out>/<stem>.obj`` as :func:`bptdata.train.sampler.sample`
writes it, against the reference whose stem is the same (any mesh format, or an ``.npy`` cloud).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..io.load import load_mesh
from ..quantize import normalize

#: file types a reference may have (the first match by stem wins, in this order)
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off", ".npy")


def chamfer_hausdorff(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Chamfer and Hausdorff distance of two point sets.

    Parameters
    ----------
    a : (N, 3) float, b : (M, 3) float

    Returns
    -------
    chamfer : float
        ``mean_a min_b |a - b| + mean_b min_a |a - b|`` (the sum of both directions).
    hausdorff : float
        ``max(max_a min_b |a - b|, max_b min_a |a - b|)``.
    """
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(da.mean() + db.mean()), float(max(da.max(), db.max()))


def surface_points(path: str | os.PathLike, count: int = 1024, seed: int = 0) -> np.ndarray:
    """(count, 3) points uniform on a mesh file's surface (or drawn from an ``.npy`` cloud),
    in the normalized frame."""
    path = Path(path)
    rng = np.random.default_rng(seed)
    if path.suffix.lower() == ".npy":
        xyz = np.load(path, allow_pickle=False)[:, :3]
        xyz = normalize(xyz)
        return xyz[rng.choice(len(xyz), count, replace=len(xyz) < count)]
    raw = load_mesh(path)
    mesh = trimesh.Trimesh(normalize(raw.vertices), raw.faces, process=False)
    if mesh.area <= 0:
        raise ValueError(f"{path}: the mesh has no surface area")
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=rng)
    return np.asarray(pts)


def find_reference(reference_dir: str | os.PathLike, stem: str) -> Path | None:
    """The reference named ``<stem>.<ext>`` in ``reference_dir``, else anywhere in its tree
    (the first in path order), or None."""
    root = Path(reference_dir)
    for suffix in MESH_SUFFIXES:
        for cand in (root / (stem + suffix), root / (stem + suffix.upper())):
            if cand.exists():
                return cand
    wanted = {stem + s for s in MESH_SUFFIXES} | {stem + s.upper() for s in MESH_SUFFIXES}
    found = sorted(p for p in root.rglob(f"{stem}.*") if p.name in wanted and p.is_file())
    for suffix in MESH_SUFFIXES:  # the suffix order decides, as in the flat folder
        for p in found:
            if p.suffix.lower() == suffix:
                return p
    return None


def sample_inputs(generated_dir: str | os.PathLike) -> dict[str, Path]:
    """Output stem -> the input it was sampled from, as ``samples.json`` records it (an
    absolute ``input_path``; an older file's ``input`` as given), where that file exists."""
    path = Path(generated_dir) / "samples.json"
    if not path.is_file():
        return {}
    try:
        entries = json.loads(path.read_text()).get("samples", [])
    except (ValueError, AttributeError) as exc:
        raise ValueError(f"{path}: damaged ({exc}); re-run bptdata sample") from None
    found = {}
    for e in entries:
        if not isinstance(e, dict) or not e.get("output"):
            continue
        src = Path(e.get("input_path") or e.get("input", ""))
        if src.is_file():
            found[Path(e["output"]).stem] = src
    return found


def evaluate(
    generated_dir: str | os.PathLike,
    reference_dir: str | os.PathLike | None = None,
    num_points: int = 1024,
    seed: int = 0,
) -> dict:
    """Chamfer and Hausdorff distance of every generated ``*.obj`` to its reference.

    Parameters
    ----------
    generated_dir : path
        Output of ``bptdata sample`` (``<stem>.obj`` per input).
    reference_dir : path, optional
        Meshes (or ``.npy`` clouds) named ``<stem>.<ext>``, in the folder or anywhere in its
        tree. A sample with none there is compared to the input ``samples.json`` records for
        it (the file ``bptdata sample`` read), so the inputs need no copying.
    num_points : int
        Points sampled on each surface (1024, as in the paper).
    seed : int
        Seed of the point sampling.

    Returns
    -------
    dict with ``rows`` (one per generated file: ``name``, ``reference``, ``chamfer``,
    ``hausdorff``, ``error``), ``mean_chamfer``, ``mean_hausdorff`` (over the rows without an
    error; None when there are none) and ``evaluated`` / ``failed`` counts.
    """
    rows = []
    inputs = sample_inputs(generated_dir)
    for gen in sorted(Path(generated_dir).glob("*.obj")):
        row = {
            "name": gen.stem,
            "reference": None,
            "chamfer": None,
            "hausdorff": None,
            "error": None,
        }
        rows.append(row)
        ref = find_reference(reference_dir, gen.stem) if reference_dir is not None else None
        ref = ref or inputs.get(gen.stem)
        if ref is None:
            where = f"in {reference_dir} nor " if reference_dir is not None else ""
            row["error"] = f"no reference named {gen.stem}.* {where}in samples.json's inputs"
            continue
        row["reference"] = str(ref)
        try:
            a = surface_points(gen, num_points, seed)
            b = surface_points(ref, num_points, seed + 1)
            row["chamfer"], row["hausdorff"] = chamfer_hausdorff(a, b)
        except Exception as exc:  # one bad file never stops the others
            row["error"] = f"{type(exc).__name__}: {exc}"
    ok = [r for r in rows if r["error"] is None]
    return {
        "rows": rows,
        "evaluated": len(ok),
        "failed": len(rows) - len(ok),
        "mean_chamfer": float(np.mean([r["chamfer"] for r in ok])) if ok else None,
        "mean_hausdorff": float(np.mean([r["hausdorff"] for r in ok])) if ok else None,
        "num_points": num_points,
    }
