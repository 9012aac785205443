"""The sampler's inputs: a mesh or a point cloud file, read into the cloud that conditions it.

Point clouds come as PLY (vertices only, with or without ``nx ny nz``), XYZ / PTS text (x y z,
optionally normals; a leading count line and extra columns such as intensity or colour are
skipped), NPY / NPZ arrays ((N, 3) or (N, 6); an NPZ holds ``points`` and optionally
``normals``, or a single array) and PCD (ascii or binary; fields x y z and optionally
normal_x normal_y normal_z). A cloud without normals gets them estimated from its neighbours
and oriented outward (:func:`estimate_normals`). Any other file is a mesh, read by
:func:`bptdata.io.load.load_mesh` and normalized exactly as training data was.

An input's identity (:attr:`Input.identity`) is a hash of what it holds (the cloud's values,
or the quantized mesh), not of its name or place: the same points in any format, or the same
mesh in another file, are the same input and draw the same sample for a seed.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..constants import NUM_POINTS
from ..io.load import load_mesh
from ..points import sample_surface
from ..quantize import normalize, preprocess

#: point cloud file extensions (lower case, with the dot); anything else is read as a mesh
CLOUD_EXTENSIONS = (".npy", ".npz", ".xyz", ".pts", ".pcd", ".ply")
#: points a cloud needs: normals are estimated from neighbours
MIN_POINTS = 4


class InputError(ValueError):
    """An input the sampler cannot use; the message names the file and what is expected."""


@dataclass
class Input:
    """One input read: its points (a cloud's, or sampled from the mesh) and its identity.

    ``points`` (N, 3) float64 in the normalized frame; ``normals`` (N, 3) float32 unit, or None
    until estimated; ``kind`` is ``"mesh"`` or ``"point cloud"``; ``normals_from`` is
    ``"file"``, ``"mesh"`` or ``"estimated"``.
    """

    path: Path
    kind: str
    points: np.ndarray
    normals: np.ndarray | None
    identity: str
    normals_from: str = "file"


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """(N, 3) unit normals of a point cloud (N, 3): PCA of the k nearest neighbours, each
    flipped to face away from the cloud's centre (outward for the closed, roughly star-shaped
    objects BPT generates)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    _, nn = cKDTree(p).query(p, k=min(k, len(p)))
    nb = p[nn] - p[nn].mean(axis=1, keepdims=True)  # (N, k, 3)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    normals = vecs[:, :, 0]  # eigenvector of the smallest eigenvalue
    flip = np.einsum("ni,ni->n", normals, p - p.mean(axis=0)) < 0
    normals[flip] *= -1
    return normals.astype(np.float32)


def _cloud_array(path: Path, arr: np.ndarray, normals: np.ndarray | None = None):
    """(xyz (N, 3), normals (N, 3) or None) of an (N, 3) or (N, 6) array, shape checked."""
    arr = np.asarray(arr)
    if arr.dtype.kind not in "fiu" or arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise InputError(
            f"{path}: a point cloud must be an (N, 3) array of points or (N, 6) of points and "
            f"normals, got {arr.dtype} {arr.shape}"
        )
    xyz = arr[:, :3].astype(np.float64)
    if arr.shape[1] == 6:
        normals = arr[:, 3:6]
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != xyz.shape:
            raise InputError(f"{path}: normals {normals.shape} for points {xyz.shape}")
    return xyz, normals


def _read_npz(path: Path):
    with np.load(path, allow_pickle=False) as z:
        names = list(z.files)
        if "points" in names:
            return _cloud_array(path, z["points"], z["normals"] if "normals" in names else None)
        if len(names) == 1:
            return _cloud_array(path, z[names[0]])
    raise InputError(
        f"{path}: an .npz point cloud holds 'points' ((N, 3) or (N, 6)) and optionally "
        f"'normals' (N, 3), or one array; it has {names}"
    )


def _read_text(path: Path):
    """XYZ / PTS: rows of numbers; columns 4-6 are normals when they are unit vectors."""
    try:
        lines = path.read_text(errors="strict").splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text point cloud (x y z per line)") from None
    rows = [re.split(r"[\s,;]+", line.strip()) for line in lines if line.strip()]
    if rows and len(rows[0]) == 1:  # PTS: a count line first
        rows = rows[1:]
    try:
        arr = np.array([[float(x) for x in r] for r in rows], dtype=np.float64)
    except ValueError:
        raise InputError(
            f"{path}: not a point cloud: every line must be numbers (x y z ...)"
        ) from None
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise InputError(f"{path}: a point cloud needs x y z on every line, got {arr.shape}")
    normals = None
    if arr.shape[1] >= 6 and np.allclose(np.linalg.norm(arr[:, 3:6], axis=1), 1, atol=1e-2):
        normals = arr[:, 3:6]
    return arr[:, :3], normals


#: numpy types of PCD's (TYPE, SIZE) pairs
_PCD_TYPES = {(t, s): f"<{t.lower()}{s}" for t in "FIU" for s in (1, 2, 4, 8) if t != "F" or s > 2}


def _read_pcd(path: Path):
    raw = path.read_bytes()
    header, fields = {}, []
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise InputError(f"{path}: not a PCD file (no DATA line)")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n = int(header["POINTS"][0])
        data = header["DATA"][0].lower()
        dtype = np.dtype(
            [(f, _PCD_TYPES[(t, s)], (c,)) for f, s, t, c in zip(fields, sizes, types, counts)]
        )
    except (KeyError, ValueError, IndexError) as exc:
        raise InputError(f"{path}: a PCD header without a usable {exc}") from None
    if data == "ascii":
        flat = np.loadtxt(raw[pos:].decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
        cols = np.cumsum([0, *counts])
        table = {f: flat[:, cols[i]] for i, f in enumerate(fields)}
    elif data == "binary":
        rec = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
        table = {f: rec[f][:, 0].astype(np.float64) for f in fields}
    else:
        raise InputError(f"{path}: PCD DATA {data} is not read; save it as ascii or binary")
    if not {"x", "y", "z"} <= set(table):
        raise InputError(f"{path}: a PCD point cloud needs fields x y z, has {fields}")
    xyz = np.stack([table["x"], table["y"], table["z"]], axis=1)
    names = ("normal_x", "normal_y", "normal_z")
    normals = np.stack([table[k] for k in names], axis=1) if set(names) <= set(table) else None
    return xyz, normals


def _read_ply_cloud(path: Path):
    """(xyz, normals) of a vertex-only PLY; None when the PLY has faces (a mesh)."""
    import trimesh

    try:
        loaded = trimesh.load(path, file_type="ply", process=False)
    except Exception as exc:  # trimesh raises many types for a bad PLY
        raise InputError(f"{path}: not a readable PLY ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.PointCloud):
        return None
    vertex = loaded.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    names = getattr(getattr(vertex, "dtype", None), "names", None) or ()
    normals = None
    if {"nx", "ny", "nz"} <= set(names):
        normals = np.stack([vertex[k].reshape(-1) for k in ("nx", "ny", "nz")], axis=1)
    return np.asarray(loaded.vertices, dtype=np.float64), normals


def _read_cloud(path: Path):
    """(xyz, normals or None) of a point cloud file; None for a PLY that is a mesh."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            return _cloud_array(path, np.load(path, allow_pickle=False))
        if suffix == ".npz":
            return _read_npz(path)
        if suffix in (".xyz", ".pts"):
            return _read_text(path)
        if suffix == ".pcd":
            return _read_pcd(path)
        return _read_ply_cloud(path)
    except (OSError, EOFError) as exc:
        if isinstance(exc, OSError) and exc.errno is not None:
            raise
        raise InputError(f"{path}: not a readable {suffix} point cloud ({exc})") from None
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not a readable {suffix} point cloud ({exc})") from None


def _digest(*arrays: np.ndarray, dtype=None) -> str:
    """sha256 of arrays' values (cast to ``dtype`` first: a cloud's float32, whatever the file
    stored, so the same points in text or binary are one input)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a if dtype is None else np.asarray(a, dtype=dtype))
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def read_input(path: str | os.PathLike, seed: int = 0, surface_points: int = NUM_POINTS) -> Input:
    """A mesh or point cloud file, checked and normalized as training data was.

    A mesh's ``surface_points`` (50k, as in training) are sampled from its quantized form
    with a generator seeded by ``seed`` and the mesh itself; a cloud keeps its own points.

    Raises
    ------
    InputError
        When the file is not a usable mesh or point cloud (the message names the file and what
        is expected).
    """
    path = Path(path)
    cloud = _read_cloud(path) if path.suffix.lower() in CLOUD_EXTENSIONS else None
    if cloud is not None:
        xyz, normals = cloud
        if len(xyz) < MIN_POINTS:
            raise InputError(f"{path}: a point cloud needs at least {MIN_POINTS} points")
        if not np.isfinite(xyz).all() or (normals is not None and not np.isfinite(normals).all()):
            raise InputError(f"{path}: the point cloud holds non-finite values")
        ident = _digest(xyz, *(() if normals is None else (normals,)), dtype=np.float32)
        if normals is not None:
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            normals = (normals / np.maximum(length, 1e-12)).astype(np.float32)
        return Input(path, "point cloud", normalize(xyz), normals, ident, "file")
    raw = load_mesh(path)
    q = preprocess(raw.vertices, raw.faces)
    if len(q.faces) == 0:
        raise InputError(f"{path}: every face collapsed under quantization")
    ident = _digest(q.vertices, q.faces)
    rng = np.random.default_rng([seed, int(ident[:16], 16)])
    xyz, nrm, _ = sample_surface(q.vertices, q.faces, surface_points, rng)
    return Input(path, "mesh", xyz, nrm, ident, "mesh")


def conditioning(inp: Input, num_points: int, seed: int = 0) -> np.ndarray:
    """(num_points, 6) float32 of an input: a pick of its points (seeded by ``seed`` and its
    identity) with their normals, estimated first where the input has none."""
    if inp.normals is None:
        inp.normals, inp.normals_from = estimate_normals(inp.points), "estimated"
    rng = np.random.default_rng([seed, int(inp.identity[16:32], 16)])
    n = len(inp.points)
    pick = rng.choice(n, num_points, replace=n < num_points)
    return np.concatenate([inp.points[pick], inp.normals[pick]], axis=1).astype(np.float32)


def input_points(
    path: str | os.PathLike, num_points: int = 4096, seed: int = 0, surface_points: int = NUM_POINTS
) -> np.ndarray:
    """The conditioning cloud of one input file, normalized as training data was.

    Parameters
    ----------
    path : path-like
        A mesh file (anything :func:`bptdata.io.load.load_mesh` reads) or a point cloud
        (see the module: PLY, XYZ/PTS, NPY/NPZ, PCD; normals estimated when absent).
    num_points : int
        Points returned (the model's ``num_points``).
    seed : int
        Seed of the surface sampling and the pick (with the input's identity).
    surface_points : int
        Points sampled from a mesh before picking (50k, as in training).

    Returns
    -------
    (num_points, 6) float32: xyz in the normalized frame and unit normals.
    """
    return conditioning(read_input(path, seed, surface_points), num_points, seed)
