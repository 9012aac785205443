"""scripts/quality_primitives.py builds an editor's primitives as an editor does: closed shells,
the valences of their construction, faces outward; seeded."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))

from quality_primitives import (  # noqa: E402
    MAX_FACES,
    MIN_FACES,
    _grid_quads,
    _split,
    cylinder,
    generated,
    icosphere,
    torus,
    tube,
    uv_sphere,
)


def _edges(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def _closed(f: np.ndarray) -> bool:
    return bool((_edges(f)[1] == 2).all())


def _valence(f: np.ndarray, nv: int) -> np.ndarray:
    return np.bincount(_edges(f)[0].reshape(-1), minlength=nv)


def _volume(v: np.ndarray, f: np.ndarray) -> float:
    p = v[f]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6)


def test_icosphere_has_twelve_poles_of_valence_five():
    v, f = icosphere(2)
    assert f.shape == (320, 3) and len(v) == 162
    assert _closed(f)
    val = _valence(f, len(v))
    assert (val == 5).sum() == 12 and (val == 6).sum() == 150
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0)


def test_uv_sphere_has_two_poles_and_quad_rings():
    v, f = uv_sphere(10, 6, "fixed")
    assert len(f) == 2 * 10 * (6 - 2) + 2 * 10 and _closed(f)
    val = _valence(f, len(v))
    # the poles' fans of 10; the rings a triangulated quad grid (5 and 6 edges each)
    assert np.bincount(val).tolist() == [0, 0, 0, 0, 0, 20, 30, 0, 0, 0, 2]
    assert (val[-2:] == 10).all()


def test_splits_of_a_quad_grid():
    v = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0), indexing="ij"), -1).reshape(-1, 2)
    v = np.concatenate([v, np.zeros((16, 1))], axis=1)
    q = _grid_quads(4, 4, False)
    assert len(q) == 9
    pv, pf = _split(q, v, "poke")
    assert len(pv) == 16 + 9 and len(pf) == 36
    assert (_valence(pf, len(pv))[16:] == 4).all()  # each quad's centre
    _, ff = _split(q, v, "fixed")
    _, fa = _split(q, v, "alternate")
    assert len(ff) == len(fa) == 18
    assert not np.array_equal(_edges(ff)[0], _edges(fa)[0])  # other diagonals


def test_cylinder_torus_and_tube_are_closed():
    rng = np.random.default_rng(0)
    for _v, f in (
        cylinder(8, 2, "shorter"),
        cylinder(6, 1, "poke", 0.2),
        torus(16, 6, 0.2, "fixed"),
        tube(5, 12, "alternate", rng),
    ):
        assert _closed(f)
    v, f = torus(16, 6, 0.2, "fixed")
    assert len(v) - len(_edges(f)[0]) + len(f) == 0  # a torus's Euler characteristic


def test_generated_is_seeded_outward_and_in_range():
    a, b = generated(24), generated(24)
    assert [n for n, *_ in a] == [n for n, *_ in b]
    assert all(np.array_equal(x[2], y[2]) for x, y in zip(a, b))
    assert all(MIN_FACES <= len(f) <= MAX_FACES for *_, f in a)
    # a single closed primitive faces outward
    one = [(v, f) for n, k, v, f in a if k == "icosphere" and _closed(f)]
    assert one and all(_volume(v, f) > 0 for v, f in one)
    other = generated(25)[0][2]
    assert other.shape != a[0][2].shape or not np.array_equal(other, a[0][2])
