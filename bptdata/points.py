"""Area-weighted surface points with face normals, sampled from a quantized mesh.

The trainer conditions on a point cloud of the mesh's surface (paper, section 4: 50k points per
mesh, 4096 of them drawn per step). Points are sampled from the *quantized* mesh, dequantized to
the normalized cube ``[-1, 1]^3`` with :func:`bptdata.quantize.dequantize`, so the cloud describes
exactly the geometry the tokens encode. The draw is seeded from the mesh's uid
(:func:`uid_seed`), so a re-run, a resume or another worker count gives the same points.
"""

from __future__ import annotations

import hashlib

import numpy as np

from .constants import QUANT_BITS
from .quantize import dequantize

#: faces whose doubled area is at most this (in the [-1, 1] cube) are not sampled: they have no
#: surface and no defined normal. A 7-bit quantized non-degenerate triangle has doubled area at
#: least (2 / 128) ** 2 / 2 = 1.2e-4 along an axis plane, far above it.
MIN_DOUBLE_AREA = 1e-12


class NoSurface(ValueError):
    """Every face of the mesh has zero area: there is no surface to sample."""


def uid_seed(uid: str, salt: int = 0) -> int:
    """A 64-bit seed derived from a mesh uid (and a run-wide ``salt``), stable across runs.

    Python's ``hash`` is salted per process, so the seed comes from sha256 instead.
    """
    digest = hashlib.sha256(f"{salt}:{uid}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def face_normals_areas(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals and areas of triangles.

    Parameters
    ----------
    corners : (F, 3, 3) float
        Corner coordinates of each face, in the face's corner order.

    Returns
    -------
    normals : (F, 3) float64
        Unit normals (right-hand rule over the corner order); zeros where the area is zero.
    areas : (F,) float64
    """
    c = np.asarray(corners, dtype=np.float64)
    cross = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])  # (F, 3)
    double = np.linalg.norm(cross, axis=1)  # (F,)
    normals = np.zeros_like(cross)
    ok = double > MIN_DOUBLE_AREA
    normals[ok] = cross[ok] / double[ok, None]
    areas = np.where(ok, double / 2.0, 0.0)
    return normals, areas


def sample_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    count: int,
    seed: int | np.random.Generator,
    bits: int = QUANT_BITS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample ``count`` points uniformly by area on a quantized mesh, with their face normals.

    Each point picks a face with probability proportional to its area (zero-area faces never),
    then a uniform point inside it (two uniforms folded into the triangle). Points come in a
    random order, so any prefix of them is itself an area-weighted sample.

    Parameters
    ----------
    vertices : (V, 3) int
        Quantized coordinates in ``[0, 2**bits)``; dequantized to ``[-1, 1]`` before sampling.
    faces : (F, 3) int
        Vertex indices.
    count : int
        Points to draw (``N``).
    seed : int or numpy.random.Generator
        Seed of the draw; :func:`uid_seed` of the mesh's uid in the tokenize stage.
    bits : int
        Quantization bits (7 in the reference).

    Returns
    -------
    points : (N, 3) float32
        Points on the surface in ``[-1, 1]^3``.
    normals : (N, 3) float32
        Unit normal of the face each point lies on.
    face_index : (N,) int64
        The face each point was drawn from.

    Raises
    ------
    NoSurface
        When every face has zero area (or there are no faces).
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    v = dequantize(vertices, bits).astype(np.float64)  # (V, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    corners = v[f]  # (F, 3, 3)
    normals, areas = face_normals_areas(corners)
    total = areas.sum()
    if len(areas) == 0 or total <= 0.0:
        raise NoSurface(f"all {len(f)} faces have zero area")
    # area-weighted face choice: multinomial counts per face (zero-area faces get none), in a
    # random order; as a draw of ``count`` iid faces, but without a binary search per point
    per_face = rng.multinomial(count, areas / total)  # (F,)
    face_index = rng.permutation(np.repeat(np.arange(len(f)), per_face))  # (N,)
    # uniform point in the triangle: fold (u, w) with u + w > 1 back into the lower triangle
    u = rng.random(count)
    w = rng.random(count)
    fold = u + w > 1.0
    u[fold] = 1.0 - u[fold]
    w[fold] = 1.0 - w[fold]
    origin = np.take(corners[:, 0], face_index, axis=0)  # (N, 3)
    e1 = np.take(corners[:, 1] - corners[:, 0], face_index, axis=0)
    e2 = np.take(corners[:, 2] - corners[:, 0], face_index, axis=0)
    points = origin + u[:, None] * e1 + w[:, None] * e2
    return (
        points.astype(np.float32),
        np.take(normals, face_index, axis=0).astype(np.float32),
        face_index,
    )
