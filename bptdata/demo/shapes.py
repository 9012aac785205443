"""Artist-like assets composed from trimesh primitives (chairs, tables, lamps, towers, rockets,
...), each a list of named parts with node transforms, from a seed."""

from __future__ import annotations

from collections.abc import Callable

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
