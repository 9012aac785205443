"""Near-duplicate search on the corpus's artist files and copies of them made here.

Every artist file is loaded and quantized as ingest does; each gets one copy per transform
(90-degree rotation, mirror, the other diagonal of its coplanar quads, a part removed or added,
re-export jitter, a decimated LOD, merged into a kit scene with two other assets) and a few
combinations. All of them together go through :func:`bptdata.neargroups.find_groups`:

- recall: the share of copies that land in their original's group, per transform;
- false grouping: on the originals alone, the share of pairs of distinct assets that share a
  group; every group found is listed, and drawn side by side into ``--out`` when given.

Loaded meshes are cached under ``--cache`` (outside the repository).

Use: python scripts/eval_neardup.py ../shared/corpus/artist --cache /work/cache-n --out /tmp/nd
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from bptdata.io.load import load_mesh
from bptdata.neardup import MATCH, PERMS, signature
from bptdata.neargroups import find_groups
from bptdata.quantize import preprocess

SINGLE = ["rot90", "mirror", "retri", "part_removed", "part_added", "jitter", "lod", "kit"]
COMBOS = [
    "rot90+mirror+jitter",
    "retri+lod+rot90",
    "part_removed+mirror+jitter",
    "part_added+rot90+retri",
    "kit+rot90+jitter",
]


def load_cached(path: Path, cache: Path) -> tuple[np.ndarray, np.ndarray]:
    key = cache / (str(path).replace("/", "__") + ".npz")
    if key.exists():
        z = np.load(key)
        return z["v"], z["f"]
    raw = load_mesh(path)
    v, f = np.asarray(raw.vertices, np.float64), np.asarray(raw.faces, np.int64)
    np.savez(key, v=v, f=f)
    return v, f


def _rotation(rng, proper: bool) -> np.ndarray:
    """A signed permutation matrix other than the identity (det +1 if ``proper``, else -1)."""
    while True:
        order, flips = PERMS[rng.integers(1, len(PERMS))]
        m = np.zeros((3, 3))
        for k, (o, s) in enumerate(zip(order, flips)):
            m[k, o] = -1.0 if s else 1.0
        if (np.linalg.det(m) > 0) == proper:
            return m


def _components(f: np.ndarray, n: int) -> np.ndarray:
    g = coo_matrix((np.ones(2 * len(f)), (f[:, :2].ravel(), f[:, 1:].ravel())), shape=(n, n))
    return connected_components(g, directed=False)[1][f[:, 0]]


def _areas(v, f):
    c = v[f]
    return np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1) / 2


def retriangulate(v, f, rng):
    """Flip the shared edge of disjoint coplanar face pairs (the other diagonal of a quad)."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    directed = {}
    for i, face in enumerate(f.tolist()):
        for k in range(3):
            directed[(face[k], face[(k + 1) % 3])] = (i, face[(k + 2) % 3])
    used = np.zeros(len(f), dtype=bool)
    out = f.copy()
    flipped = 0
    for (a, b), (i, c) in directed.items():
        other = directed.get((b, a))
        if other is None or used[i]:
            continue
        j, d = other
        if i == j or used[j] or c == d or float(n[i] @ n[j]) < 0.9999:
            continue
        out[i], out[j] = (a, d, c), (d, b, c)
        used[i] = used[j] = True
        flipped += 1
    return v, out, flipped


def remove_part(v, f, rng):
    comp = _components(f, len(v))
    area = _areas(v, f)
    share = np.bincount(comp, weights=area) / area.sum()
    ok = np.nonzero((share >= 0.02) & (share <= 0.25))[0]
    if len(ok):
        drop = comp == ok[np.argmax(share[ok])]
    else:  # one piece: cut off a cap of 10% of one axis
        axis = rng.integers(3)
        cen = v[f].mean(axis=1)[:, axis]
        lo, hi = v[:, axis].min(), v[:, axis].max()
        drop = cen > hi - 0.1 * (hi - lo)
    if drop.all() or not drop.any():
        drop = np.zeros(len(f), dtype=bool)
        drop[: max(1, len(f) // 10)] = True
    return v, f[~drop]


def add_part(v, f, rng):
    """A box of 15% of the extent, centred on a random vertex."""
    ext = float((v.max(axis=0) - v.min(axis=0)).max())
    c = v[rng.integers(len(v))]
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) - 0.5
    box_v = c + corners * 0.15 * ext
    box_f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return np.concatenate([v, box_v]), np.concatenate([f, box_f + len(v)])


def jitter(v, f, rng):
    ext = float((v.max(axis=0) - v.min(axis=0)).max())
    return v + rng.normal(0, 0.003 * ext, v.shape), f


def lod(v, f, rng):
    """Half the faces, decimated as a LOD tool does: on the welded surface (a file's vertices
    split at every UV seam; decimated apart, each island collapses on its own and the "LOD"
    moves by a tenth of the extent)."""
    import fast_simplification

    if len(f) < 40:
        return v, f
    v, inv = np.unique(v, axis=0, return_inverse=True)
    f = inv.reshape(-1)[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    pv, pf = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), 0.5)
    return np.asarray(pv, np.float64), np.asarray(pf, np.int64)


def kit(v, f, rng, others):
    """``v, f`` beside two other assets along x, each scaled to unit size, 0.3 apart."""
    parts = [(v, f)] + others
    order = rng.permutation(len(parts))
    vs, fs, x, base = [], [], 0.0, 0
    for k in order:
        pv, pf = parts[k]
        lo, hi = pv.min(axis=0), pv.max(axis=0)
        pv = (pv - lo) / float((hi - lo).max() or 1.0)
        vs.append(pv + [x, 0, 0])
        fs.append(pf + base)
        x += float(pv[:, 0].max()) + 0.3
        base += len(pv)
    return np.concatenate(vs), np.concatenate(fs)


def make_copy(name, v, f, rng, pool):
    for step in name.split("+"):
        if step == "rot90":
            v = v @ _rotation(rng, True).T
        elif step == "mirror":
            v = v @ _rotation(rng, False).T
        elif step == "retri":
            v, f, _ = retriangulate(v, f, rng)
        elif step == "part_removed":
            v, f = remove_part(v, f, rng)
        elif step == "part_added":
            v, f = add_part(v, f, rng)
        elif step == "jitter":
            v, f = jitter(v, f, rng)
        elif step == "lod":
            v, f = lod(v, f, rng)
        elif step == "kit":
            v, f = kit(v, f, rng, [pool[k] for k in rng.choice(len(pool), 2, replace=False)])
    return v, f


def quantized(v, f):
    q = preprocess(v, f, 7, True)
    return q.vertices, q.faces


def _false_groups(groups, names):
    members: dict[int, list[int]] = {}
    for i, g in enumerate(groups.group):
        members.setdefault(int(g), []).append(i)
    multi = [m for m in members.values() if len(m) > 1]
    pairs = sum(len(m) * (len(m) - 1) // 2 for m in multi)
    return multi, pairs


def render_groups(multi, meshes, names, out: Path, limit: int = 40):
    from PIL import Image

    from bptdata.stats.render import render_mesh

    out.mkdir(parents=True, exist_ok=True)
    for k, m in enumerate(sorted(multi, key=len, reverse=True)[:limit]):
        tiles = [render_mesh(*meshes[i], size=160) for i in m[:6]]
        sheet = Image.new("RGB", (160 * len(tiles), 160), (255, 255, 255))
        for t, tile in enumerate(tiles):
            sheet.paste(tile, (160 * t, 0))
        sheet.save(out / f"group_{k:02d}.png")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("corpus", type=Path)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/bptdata-neardup-cache"))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--limit", type=int, default=0, help="first N files only (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=1, help="copies of every k-th file only")
    ap.add_argument("--match", type=float, default=MATCH, help="similarity of an edge")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    paths = sorted(args.corpus.rglob("*.glb"))
    paths = paths[: args.limit] if args.limit else paths
    names = [str(p.relative_to(args.corpus)) for p in paths]
    raws = [load_cached(p, args.cache) for p in paths]
    originals = [quantized(v, f) for v, f in raws]
    t0 = time.process_time()
    sigs = [signature(*q) for q in originals]
    sig_s = time.process_time() - t0
    t0 = time.process_time()
    alone = find_groups(sigs, names, match=args.match)
    find_s = time.process_time() - t0
    multi, wrong = _false_groups(alone, names)
    total = len(names) * (len(names) - 1) // 2
    print(f"{len(names)} artist files; signatures {sig_s / len(names) * 1e3:.2f} ms CPU each;")
    print(
        f"originals alone: search {find_s:.1f} s CPU, {alone.candidates} candidate pairs "
        f"checked, {len(alone.edges)} edges,"
    )
    print(f"{len(multi)} groups of 2+, {wrong} of {total} pairs grouped = {wrong / total:.4%}")
    for m in sorted(multi, key=len, reverse=True):
        print("  group:", ", ".join(names[i] for i in m))
    if args.out:
        render_groups(multi, originals, names, args.out / "originals")
    # copies: each transform of each original, all searched together with the originals
    rng_pool = [(v, f) for v, f in raws]
    copies, keys, owner, kinds = [], [], [], []
    for i, (v, f) in enumerate(raws):
        if i % args.every:
            continue
        for t, name in enumerate(SINGLE + COMBOS):
            rng = np.random.default_rng([args.seed, i, t])
            cv, cf = make_copy(name, v, f, rng, rng_pool)
            q = quantized(cv, cf)
            if len(q[1]) == 0:
                continue
            copies.append(q)
            keys.append(f"~copy/{names[i]}/{name}")
            owner.append(i)
            kinds.append(name)
    t0 = time.process_time()
    csigs = [signature(*q) for q in copies]
    t1 = time.process_time()
    both = find_groups(sigs + csigs, names + keys, match=args.match)
    t2 = time.process_time()
    n = len(names)
    found: dict[str, list[int]] = {}
    missed = []
    for k, (i, kind) in enumerate(zip(owner, kinds)):
        hit = both.group[n + k] == both.group[i]
        found.setdefault(kind, []).append(int(hit))
        if not hit:
            missed.append(keys[k])
    print(
        f"\n{len(copies)} copies; signatures {(t1 - t0) / len(copies) * 1e3:.2f} ms each; "
        f"search over {n + len(copies)}: {t2 - t1:.1f} s CPU, {both.candidates} pairs checked"
    )
    allhits = [h for v in found.values() for h in v]
    print(f"recall, all copies: {np.mean(allhits):.2%} ({sum(allhits)} of {len(allhits)})")
    for kind in SINGLE + COMBOS:
        h = found.get(kind, [])
        print(f"  {kind:28s} {np.mean(h):7.2%}  ({sum(h)} of {len(h)})")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "missed.json").write_text(json.dumps(missed, indent=1))
    print(f"missed ({len(missed)}): " + ", ".join(missed[:30]))


if __name__ == "__main__":
    main()
