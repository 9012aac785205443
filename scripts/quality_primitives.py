"""Generated positives for the quality model: meshes made as a modeller makes organic low-poly shapes.

A modeller's planet, bush or cactus often starts from an editor's primitive (a UV sphere, an
icosphere, a cylinder, a subdivided cube, a torus), pushed by a smooth noise (a displace or
proportional-editing pass) and put together with a few other such parts. The corpus holds few
of them outside one pack, so a pack of them held out is judged against shapes the model never
saw. These meshes join the training folds only, as artist rows (their own groups, one per
primitive kind), never the validation: the tables stay the corpus's files and what the reduction
tools make of them. Seeded; cached under ``--cache`` (``meshes/gen-<code hash>__*.npz``) by
scripts/quality_data.py.
"""

from __future__ import annotations

import numpy as np

#: meshes generated per primitive kind, and the face counts kept (others are drawn again)
PER_KIND, MIN_FACES, MAX_FACES = 40, 200, 6000
KINDS = ["uvsphere", "icosphere", "cylinder", "cube", "torus", "cluster", "plant"]
#: the primitives a part is drawn from
PARTS = ["uvsphere", "icosphere", "cylinder", "cube", "torus", "cone", "tube"]


#: how an editor's quads become triangles: on the 0-2 diagonal, on the shorter diagonal, on
#: alternating diagonals (a grid's "union jack"), or poked (a new vertex at each quad's centre)
SPLITS = ["fixed", "shorter", "alternate", "poke"]


def _split(quads: np.ndarray, v: np.ndarray, how: str):
    """The vertices (V, 3) (a poke adds one a quad) and each quad (Q, 4) as triangles (F, 3),
    split as ``how`` (:data:`SPLITS`) says."""
    q = quads
    if how == "shorter":
        d02 = ((v[q[:, 0]] - v[q[:, 2]]) ** 2).sum(1)
        d13 = ((v[q[:, 1]] - v[q[:, 3]]) ** 2).sum(1)
        q = np.where((d13 < d02)[:, None], q[:, [1, 2, 3, 0]], q)
    elif how == "alternate":
        q = np.where((np.arange(len(q)) % 2 == 1)[:, None], q[:, [1, 2, 3, 0]], q)
    elif how == "poke":
        c = len(v) + np.arange(len(q))
        v = np.concatenate([v, v[q].mean(axis=1)])
        f = np.concatenate([np.stack([q[:, k], q[:, (k + 1) % 4], c], 1) for k in range(4)])
        return v, f
    return v, np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


def _grid_quads(r: int, s: int, wrap: bool) -> np.ndarray:
    """Quads (Q, 4) of an r x s vertex grid, wrapped around the second axis when ``wrap``."""
    i, j = np.meshgrid(np.arange(r - 1), np.arange(s if wrap else s - 1), indexing="ij")
    i, j = i.ravel(), j.ravel()
    jn = (j + 1) % s
    return np.stack([i * s + j, i * s + jn, (i + 1) * s + jn, (i + 1) * s + j], axis=1)


def uv_sphere(seg: int, rings: int, split: str):
    """An editor's UV sphere: ``seg`` around, ``rings`` from pole to pole, fans at the poles."""
    th = np.linspace(0, np.pi, rings + 1)[1:-1]
    ph = np.arange(seg) * 2 * np.pi / seg
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    n = len(v)
    v = np.concatenate([v, [[0, 0, 1], [0, 0, -1]]])
    j = np.arange(seg)
    f = []
    f.append(np.stack([np.full(seg, n), (j + 1) % seg, j], 1))
    last = (rings - 2) * seg
    f.append(np.stack([np.full(seg, n + 1), last + j, last + (j + 1) % seg], 1))
    v, body = _split(_grid_quads(rings - 1, seg, True), v, split)
    return v, np.concatenate([body] + f)


def icosphere(level: int):
    """An editor's icosphere: an icosahedron's faces cut in four ``level`` times, on the sphere."""
    g = (1 + 5**0.5) / 2
    v = [
        [-1, g, 0],
        [1, g, 0],
        [-1, -g, 0],
        [1, -g, 0],
        [0, -1, g],
        [0, 1, g],
        [0, -1, -g],
        [0, 1, -g],
        [g, 0, -1],
        [g, 0, 1],
        [-g, 0, -1],
        [-g, 0, 1],
    ]
    f = [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ]
    v, f = np.array(v, float), np.array(f)
    for _ in range(level):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        ue, inv = np.unique(e, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(3, -1).T  # the midpoints of edges 01, 12, 20
        v = np.concatenate([v, (v[ue[:, 0]] + v[ue[:, 1]]) / 2])
        a, b, c = f.T
        ab, bc, ca = mid.T
        f = np.concatenate(
            [np.stack(x, 1) for x in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))]
        )
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def cylinder(seg: int, cuts: int, split: str, top: float = 1.0):
    """An editor's cylinder (a cone when ``top``, the top's radius over the bottom's, is under
    1): ``seg`` around, ``cuts`` loops along it, caps as fans (n-gons)."""
    ph = np.arange(seg) * 2 * np.pi / seg
    z = np.linspace(-1, 1, cuts + 2)
    zz, pp = np.meshgrid(z, ph, indexing="ij")
    r = 0.5 * (1 - (zz + 1) / 2 * (1 - top))
    v = np.stack([r * np.cos(pp), r * np.sin(pp), zz], -1).reshape(-1, 3)
    n = len(v)
    v = np.concatenate([v, [[0, 0, -1], [0, 0, 1]]])
    j = np.arange(seg)
    top = (cuts + 1) * seg
    caps = [
        np.stack([np.full(seg, n), (j + 1) % seg, j], 1),
        np.stack([np.full(seg, n + 1), top + j, top + (j + 1) % seg], 1),
    ]
    v, body = _split(_grid_quads(cuts + 2, seg, True), v, split)
    return v, np.concatenate([body] + caps)


def cube(cuts: int, spherify: float, split: str):
    """A subdivided cube (``cuts`` quads a side), pushed ``spherify`` of the way to a sphere."""
    t = np.linspace(-1, 1, cuts + 1)
    vs, fs, off = [], [], 0
    for axis in range(3):
        for sign in (-1, 1):
            a, b = np.meshgrid(t, t, indexing="ij")
            p = np.zeros((cuts + 1, cuts + 1, 3))
            p[..., axis] = sign
            p[..., (axis + 1) % 3], p[..., (axis + 2) % 3] = a, b * sign
            vs.append(p.reshape(-1, 3))
            fs.append(_grid_quads(cuts + 1, cuts + 1, False) + off)
            off += (cuts + 1) ** 2
    v = np.concatenate(vs)
    key = np.round(v * cuts).astype(int)  # the faces' shared border vertices welded
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    v, q = v[first], inv.reshape(-1)[np.concatenate(fs)]
    v = (1 - spherify) * v + spherify * v / np.linalg.norm(v, axis=1, keepdims=True)
    return _split(q, v, split)


def torus(major: int, minor: int, ratio: float, split: str):
    """An editor's torus (a planet's ring): ``major`` around, ``minor`` around its tube."""
    u = np.arange(major) * 2 * np.pi / major
    w = np.arange(minor) * 2 * np.pi / minor
    uu, ww = np.meshgrid(u, w, indexing="ij")
    r = 1 + ratio * np.cos(ww)
    v = np.stack([r * np.cos(uu), r * np.sin(uu), ratio * np.sin(ww)], -1).reshape(-1, 3)
    q = _grid_quads(major + 1, minor, True)
    q = np.where(q >= major * minor, q - major * minor, q)  # wrapped the other way too
    return _split(q, v, split)


def tube(sides: int, steps: int, split: str, rng):
    """A curve with a bevel made a mesh (a stem, a vine, a tentacle): a ``sides``-gon swept
    along a smooth random path of ``steps`` points, tapering, its ends capped as fans."""
    turn = np.cumsum(rng.normal(size=(steps, 3)) * 0.25, axis=0)
    d = np.array([0, 0, 1.0]) + turn
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    path = np.cumsum(d, axis=0) * (2.0 / steps)
    path -= path.mean(axis=0)
    ref = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    a = np.cross(d, ref)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(d, a)
    r = rng.uniform(0.03, 0.15) * np.linspace(1, rng.uniform(0.1, 1), steps)
    ph = np.arange(sides) * 2 * np.pi / sides
    v = (
        path[:, None]
        + r[:, None, None]
        * (np.cos(ph)[None, :, None] * a[:, None] + np.sin(ph)[None, :, None] * b[:, None])
    ).reshape(-1, 3)
    n = len(v)
    v = np.concatenate([v, path[[0, -1]]])
    j = np.arange(sides)
    top = (steps - 1) * sides
    caps = [
        np.stack([np.full(sides, n), (j + 1) % sides, j], 1),
        np.stack([np.full(sides, n + 1), top + j, top + (j + 1) % sides], 1),
    ]
    v, body = _split(_grid_quads(steps, sides, True), v, split)
    return v, np.concatenate([body] + caps)


def displace(v: np.ndarray, rng, amount: float) -> np.ndarray:
    """``v`` pushed along its direction from the centre by a smooth noise (a few plane waves of
    low frequency, as a displace modifier's clouds texture at a large scale)."""
    d = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
    k = int(rng.integers(2, 7))
    w = rng.normal(size=(k, 3)) * rng.uniform(1, 4, size=(k, 1))
    a = rng.uniform(0.3, 1, size=k) * amount / np.sqrt(k)
    ph = rng.uniform(0, 2 * np.pi, size=k)
    s = (a * np.sin(v @ w.T + ph)).sum(axis=1)
    return v + d * s[:, None]


def _part(kind: str, rng):
    split = str(rng.choice(SPLITS))
    if kind == "uvsphere":
        return uv_sphere(int(rng.integers(5, 49)), int(rng.integers(4, 33)), split)
    if kind == "icosphere":
        return icosphere(int(rng.integers(1, 5)))
    if kind == "cylinder":
        return cylinder(int(rng.integers(5, 41)), int(rng.integers(0, 25)), split)
    if kind == "cone":
        return cylinder(
            int(rng.integers(3, 17)),
            int(rng.integers(0, 6)),
            split,
            float(rng.uniform(0.02, 0.6)),
        )
    if kind == "tube":
        return tube(int(rng.integers(3, 9)), int(rng.integers(6, 61)), split, rng)
    if kind == "cube":
        return cube(int(rng.integers(2, 17)), float(rng.uniform(0, 1)), split)
    return torus(
        int(rng.integers(12, 65)), int(rng.integers(4, 17)), float(rng.uniform(0.05, 0.4)), split
    )


def primitive(kind: str, rng) -> tuple[np.ndarray, np.ndarray]:
    """One generated mesh of ``kind`` (:data:`KINDS`): a displaced primitive, with up to a few
    smaller low-poly parts beside it (moons, a ring, leaves), or for ``cluster`` several
    overlapping displaced blobs (a bush, a cloud, a tree's crown). Vertices (V, 3), faces (F, 3)."""
    if kind == "cluster":
        parts = [
            (str(rng.choice(["uvsphere", "icosphere", "cube"])), 1.0)
            for _ in range(int(rng.integers(2, 9)))
        ]
    elif kind == "plant":  # stems or vines, leaves (flattened cones), now and then a fruit
        parts = (
            [("tube", 1.0)] * int(rng.integers(1, 4))
            + [("leaf", 0.6)] * int(rng.integers(2, 12))
            + [("uvsphere", 0.4)] * int(rng.poisson(0.5))
        )
    else:
        parts = [(kind, 1.0)] + [
            (str(rng.choice(PARTS)), 0.5) for _ in range(int(rng.poisson(0.7)))
        ]
    vs, fs, off = [], [], 0
    for i, (k, size) in enumerate(parts):
        v, f = _part("cone" if k == "leaf" else k, rng)
        if k == "leaf":  # flattened and bent along its length
            v = v * [1, rng.uniform(0.05, 0.3), 1]
            v[:, 1] += rng.uniform(-0.4, 0.4) * v[:, 2] ** 2
        p = v[f]
        if np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() < 0:
            f = f[:, ::-1]  # outward, as an editor's primitives face
        v = displace(v, rng, float(rng.uniform(0, 0.3)))
        if rng.random() < 0.5:  # an editor's "randomize vertices": a jitter under an edge long
            e = v[f[:, 0]] - v[f[:, 1]]
            step = float(np.sqrt((e * e).sum(1)).mean())
            v = v + rng.uniform(-1, 1, size=v.shape) * step * rng.uniform(0.05, 0.35)
        scale = rng.uniform(0.4, 1.0, size=3) if i else rng.uniform(0.35, 1.4, size=3)
        rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        v = (v * scale * size) @ rot
        if i:
            v = v + rng.normal(size=3) * {"cluster": 0.6, "plant": 0.3}.get(kind, 1.3)
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def generated(seed: int):
    """Every generated positive: (name, kind, vertices, faces), PER_KIND of each kind, seeded."""
    out = []
    for kind in KINDS:
        rng = np.random.default_rng([seed, KINDS.index(kind)])
        made = 0
        while made < PER_KIND:
            v, f = primitive(kind, rng)
            if MIN_FACES <= len(f) <= MAX_FACES:
                out.append((f"gen__{kind}__{made:03d}", kind, v, f))
                made += 1
    return out
