"""Near-duplicate signatures, the exact check and the groups, on meshes built here."""

from __future__ import annotations

import numpy as np
import pytest

from bptdata import neardup
from bptdata.nearcheck import agreements, similarities, similarity
from bptdata.neardup import PERMS, coords, frames, signature
from bptdata.neargroups import band_keys, candidate_pairs, find_groups
from bptdata.quantize import preprocess

_BOX_F = np.array(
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


def boxes(spec) -> tuple[np.ndarray, np.ndarray]:
    """A mesh of axis-aligned boxes, each ``(lo, hi)``: (V, 3) float, (F, 3) int."""
    vs, fs = [], []
    for lo, hi in spec:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
        vs.append(lo + corners * (hi - lo))
        fs.append(_BOX_F + 8 * len(fs))
    return np.concatenate(vs), np.concatenate(fs)


def chair():
    legs = [((x, 0, z), (x + 0.1, 0.5, z + 0.1)) for x in (0, 0.5) for z in (0, 0.5)]
    return boxes(legs + [((0, 0.5, 0), (0.6, 0.6, 0.6)), ((0, 0.6, 0), (0.6, 1.3, 0.08))])


def table():
    legs = [((x, 0, z), (x + 0.08, 0.7, z + 0.08)) for x in (0, 1.5) for z in (0, 0.8)]
    return boxes(legs + [((0, 0.7, 0), (1.58, 0.78, 0.88))])


def lamp():
    return boxes(
        [
            ((0.3, 0, 0.3), (0.7, 0.05, 0.7)),
            ((0.47, 0, 0.47), (0.53, 1.6, 0.53)),
            ((0.2, 1.3, 0.2), (0.8, 1.7, 0.8)),
        ]
    )


def stairs():
    return boxes([((0, 0, i * 0.3), (1.0, 0.3 * (i + 1), 0.3 * (i + 1))) for i in range(5)])


def quantized(v, f):
    q = preprocess(v, f, 7, True)
    return q.vertices, q.faces


def turned(v, k):
    order, flips = PERMS[k]
    out = v[:, list(order)].copy()
    out[:, np.array(flips)] *= -1
    return out


def subdivided(v, f):
    """Each triangle split into three at its centroid: another triangulation, same surface."""
    c = v[f].mean(axis=1)
    idx = np.arange(len(f)) + len(v)
    a, b, d = f[:, 0], f[:, 1], f[:, 2]
    nf = np.concatenate(
        [np.stack([a, b, idx], 1), np.stack([b, d, idx], 1), np.stack([d, a, idx], 1)]
    )
    return np.concatenate([v, c]), nf


def test_every_signed_permutation_is_the_same_mesh():
    v, f = chair()
    base = signature(*quantized(v, f))
    for k in range(len(PERMS)):
        other = signature(*quantized(turned(v, k), f))
        assert similarity(base.voxels[0], other.voxels[0]) >= 0.98, PERMS[k]


def test_distinct_shapes_are_not_similar():
    sigs = [signature(*quantized(*m())) for m in (chair, table, lamp, stairs)]
    for i in range(len(sigs)):
        for j in range(i + 1, len(sigs)):
            assert similarity(sigs[i].voxels[0], sigs[j].voxels[0]) < 0.8, (i, j)


def test_retriangulated_and_jittered_copies_match():
    v, f = chair()
    base = signature(*quantized(v, f))
    sv, sf = subdivided(v, f)
    jit = sv + np.random.default_rng(0).normal(0, 0.002, sv.shape)
    for copy in (signature(*quantized(sv, sf)), signature(*quantized(jit, sf))):
        assert similarity(base.voxels[0], copy.voxels[0]) >= 0.95


def test_kit_scene_gets_a_part_per_asset_and_is_found_from_each():
    (cv, cf), (tv, tf), (lv, lf) = chair(), table(), lamp()
    scene_v = np.concatenate([cv, tv + [2.5, 0, 0], lv + [5.0, 0, 0]])
    scene_f = np.concatenate([cf, tf + len(cv), lf + len(cv) + len(tv)])
    scene = signature(*quantized(scene_v, scene_f))
    assert scene.parts == 4  # the whole scene and its three assets
    meshes = [quantized(*m()) for m in (chair, table, lamp)] + [quantized(scene_v, scene_f)]
    names = ["a/chair", "b/table", "c/lamp", "d/scene"]
    g = find_groups([signature(*m) for m in meshes], names)
    assert len(set(g.group.tolist())) == 1 and g.group[0] == 0
    # the assets are kept (none is a copy of another); the scene goes, as a copy of one of them
    assert g.match[:3].tolist() == [-1, -1, -1]
    assert g.match[3] in (0, 1, 2) and g.score[3] >= 0.9


def test_groups_and_representatives_do_not_depend_on_the_input_order():
    v, f = chair()
    meshes = [
        quantized(v, f),
        quantized(turned(v, 13), f),
        quantized(*subdivided(turned(v, 40), f)),
        quantized(*table()),
        quantized(turned(table()[0], 5), table()[1]),
        quantized(*lamp()),
    ]
    names = ["x/chair", "a/chair-turned", "m/chair-sub", "t/table", "b/table-turned", "l/lamp"]
    sigs = [signature(*m) for m in meshes]
    g = find_groups(sigs, names)
    by_name = {names[i]: names[g.group[i]] for i in range(len(names))}
    assert by_name == {
        "x/chair": "a/chair-turned",
        "a/chair-turned": "a/chair-turned",
        "m/chair-sub": "a/chair-turned",
        "t/table": "b/table-turned",
        "b/table-turned": "b/table-turned",
        "l/lamp": "l/lamp",
    }
    kept = {names[i] for i in range(len(names)) if g.match[i] < 0}
    assert kept == {"a/chair-turned", "b/table-turned", "l/lamp"}
    perm = [4, 2, 0, 5, 1, 3]
    h = find_groups([sigs[i] for i in perm], [names[i] for i in perm])
    again = {names[perm[i]]: names[perm[h.group[i]]] for i in range(len(perm))}
    assert again == by_name
    assert [names[perm[i]] for i in range(len(perm)) if h.match[i] < 0] == sorted(
        kept, key=[names[i] for i in perm].index
    )


def test_keep_mode_groups_without_dropping():
    v, f = chair()
    sigs = [signature(*quantized(v, f)), signature(*quantized(turned(v, 7), f))]
    g = find_groups(sigs, ["b", "a"], reject=False)
    assert g.group.tolist() == [1, 1] and g.match.tolist() == [-1, -1]


def test_a_turned_copy_shares_most_buckets_with_its_original():
    v, f = stairs()
    a = signature(*quantized(v, f))
    b = signature(*quantized(turned(v, 29), f))
    assert len(np.intersect1d(band_keys(a.sketches[0]), band_keys(b.sketches[0]))) >= 10
    assert 1 <= len(frames(coords(a.voxels[0]), a.aspect[0])) <= 48


def test_candidate_pairs_only_within_buckets():
    keys = np.array([5, 9, 5, 7, 9, 5], dtype=np.uint64)
    ids = np.arange(6)
    pairs = candidate_pairs(keys, ids).tolist()
    assert pairs == [[0, 2], [0, 5], [1, 4], [2, 5]]
    # a bucket larger than the window is walked as a window, never all its pairs
    big = candidate_pairs(np.zeros(100, dtype=np.uint64), np.arange(100), window=4)
    assert len(big) == 97 + 98 + 99


def test_no_surface_gives_no_signature():
    assert signature(np.zeros((3, 3), int), np.array([[0, 1, 2]])) is None
    g = find_groups([None, None], ["a", "b"])
    assert g.group.tolist() == [0, 1]


@pytest.mark.parametrize("k", [1, 17, 47])
def test_mirrored_copy_is_grouped(k):
    v, f = lamp()
    sigs = [signature(*quantized(v, f)), signature(*quantized(turned(v, k), f[:, ::-1]))]
    assert find_groups(sigs, ["a", "b"]).group.tolist() == [0, 0]


def test_split_key_follows_the_group():
    from bptdata.train.data import is_val, split_key

    assert split_key({"uid": "u1"}) == "u1"
    assert split_key({"uid": "u1", "group": None}) == "u1"
    rows = [{"uid": f"u{i}", "group": "g7"} for i in range(50)]
    # every member of a group lands in the same split, whatever its uid
    assert len({is_val(split_key(r), 0.5) for r in rows}) == 1
    assert len({is_val(r["uid"], 0.5) for r in rows}) == 2


def test_group_summary_and_sheet(tmp_path):
    from PIL import Image

    from bptdata.stats.groups import describe_groups, group_sheet, group_summary

    s = group_summary(["a", "a", "b", None, "c", "c", "c"])
    assert s == {"rows": 7, "groups": 4, "grouped_rows": 5, "largest": [("c", 3), ("a", 2)]}
    assert "4 for 7 rows" in describe_groups(s)
    v, f = chair()
    path = group_sheet({"c": [quantized(v, f)] * 3, "a": [quantized(*lamp())]}, tmp_path / "g.png")
    img = Image.open(path)
    assert img.size == (3 * 128, 2 * 128)
    # the second row holds one thumbnail: the rest of it stays background
    px = np.asarray(img)
    assert (px[128:, 128:] == 255).all() and (px[128:, :128] != 255).any()


def _record(name, v, f, root=0):
    from bptdata.record import MeshRecord
    from bptdata.schema import mesh_uid

    qv, qf = quantized(v, f)
    return MeshRecord(mesh_uid(qv, qf), name, qv, qf, {}, root=root)


def test_ingest_step_names_the_kept_source_and_does_not_depend_on_unit_order():
    from bptdata.ingest.neardup import near_duplicates, signature_rows

    v, f = chair()
    recs = [
        _record("b/chair-turned.obj", turned(v, 11), f),
        _record("a/chair.obj", v, f),
        _record("c/table.obj", *table()),
        _record("a/chair.obj", turned(v, 30), f, root=1),
    ]
    rows = signature_rows(recs)
    groups, drops = near_duplicates(rows, roots=2)
    chair_uid = recs[1].uid
    assert groups == [chair_uid, chair_uid, recs[2].uid, chair_uid]
    assert set(drops) == {0, 3}
    assert drops[0].startswith("near-duplicate of a/chair.obj in input 0 (kept)")
    # units in another order (another worker count): the same groups and details
    back_groups, back_drops = near_duplicates(rows[::-1], roots=2)
    assert back_groups == groups[::-1] and back_drops == {3 - i: d for i, d in drops.items()}
    keep_groups, keep_drops = near_duplicates(rows, roots=2, reject=False)
    assert keep_groups == groups and keep_drops == {}


def test_signatures_round_trip_through_their_file(tmp_path):
    """A unit's signatures, written beside its marker and read back, are the same arrays
    (whatever fields a Signature has), and a mesh without one stays without."""
    import dataclasses

    from bptdata.ingest.neardup import read_signatures, signature_rows, write_signatures

    v, f = chair()
    recs = [_record("a.obj", v, f), _record("b.obj", *lamp(), root=1)]
    rows = signature_rows(recs) + [signature_rows(recs[:1])[0]]
    rows[-1].signature, rows[-1].source = None, "c.obj"
    write_signatures(tmp_path, 8, [])  # a unit that kept nothing
    assert read_signatures(tmp_path, 8) == []
    write_signatures(tmp_path, 7, rows)
    back = read_signatures(tmp_path, 7)
    assert [(r.uid, r.source, r.root) for r in back] == [(r.uid, r.source, r.root) for r in rows]
    assert back[2].signature is None
    for a, b in zip(rows[:2], back[:2]):
        for fld in dataclasses.fields(a.signature):
            x, y = getattr(a.signature, fld.name), getattr(b.signature, fld.name)
            if isinstance(x, list):
                assert len(x) == len(y)
                for p, q in zip(x, y):
                    assert p.dtype == q.dtype and np.array_equal(p, q)
            else:
                assert x.dtype == y.dtype and np.array_equal(x, y)


def _meshes_for_parity():
    (cv, cf), (tv, tf), (lv, lf) = chair(), table(), lamp()
    scene_v = np.concatenate([cv, tv + [2.5, 0, 0], lv + [5.0, 0, 0]])
    scene_f = np.concatenate([cf, tf + len(cv), lf + len(cv) + len(tv)])
    sv, sf = subdivided(*stairs())
    jit = sv + np.random.default_rng(3).normal(0, 0.01, sv.shape)
    return [
        quantized(cv, cf),
        quantized(turned(tv, 21), tf),
        quantized(lv, lf),
        quantized(scene_v, scene_f),
        quantized(jit, sf),
        (np.array([[0, 0, 0], [9, 0, 0], [0, 9, 0], [0, 0, 1]]), np.array([[0, 1, 2], [0, 1, 3]])),
    ]


@pytest.mark.skipif(neardup._neardup is None, reason="the C fast path is not built")
def test_c_and_numpy_give_identical_signatures():
    for v, f in _meshes_for_parity():
        c, n = signature(v, f), signature(v, f, impl="numpy")
        assert c.parts == n.parts
        for x, y in zip(c.voxels + c.sketches, n.voxels + n.sketches):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        assert c.aspect.dtype == n.aspect.dtype and np.array_equal(c.aspect, n.aspect)


@pytest.mark.skipif(neardup._neardup is None, reason="the C fast path is not built")
def test_c_and_numpy_give_identical_similarities():
    sigs = [signature(*m) for m in _meshes_for_parity()]
    vox = [v for s in sigs for v in s.voxels]
    asp = np.concatenate([s.aspect for s in sigs])
    pairs = np.array([(i, j) for i in range(len(vox)) for j in range(len(vox))])
    c = similarities(vox, asp, pairs)
    assert np.array_equal(c, similarities(vox, asp, pairs, impl="numpy"))
    assert (c[pairs[:, 0] == pairs[:, 1]] == 1.0).all()
    rng = np.random.default_rng(0)  # parts wider than any signature's (4096 samples)
    wide = [np.unique(rng.integers(0, 32**3, n)).astype(np.uint16) for n in (9000, 300, 20000)]
    wide_asp = rng.uniform(0.5, 1, (3, 3)).astype(np.float32)
    every = np.array([(i, j) for i in range(3) for j in range(3)])
    assert np.array_equal(
        similarities(wide, wide_asp, every), similarities(wide, wide_asp, every, impl="numpy")
    )
    sk = np.concatenate([k for s in sigs for k in s.sketches])
    rows = np.array([(i, j) for i in range(len(sk)) for j in range(len(sk))])
    shared = agreements(sk, rows)
    assert np.array_equal(shared, agreements(sk, rows, impl="numpy"))
    assert (shared[rows[:, 0] == rows[:, 1]] == sk.shape[1]).all() and shared.min() < 50


def test_copies_with_a_part_added_or_removed_are_grouped():
    legs = [((x, 0, z), (x + 0.1, 0.5, z + 0.1)) for x in (0, 0.5) for z in (0, 0.5)]
    body = [((0, 0.5, 0), (0.6, 0.6, 0.6)), ((0, 0.6, 0), (0.6, 1.3, 0.08))]
    variants = [
        boxes(legs + body),
        boxes(legs + body + [((0.2, 0.6, 0.2), (0.35, 0.7, 0.35))]),  # a cushion added
        boxes(legs[1:] + body),  # a leg removed
    ]
    g = find_groups([signature(*quantized(v, f)) for v, f in variants], ["a", "b", "c"])
    assert g.group.tolist() == [0, 0, 0]


def test_jittered_thin_plate_is_grouped_and_a_thicker_one_is_not():
    v, f = boxes([((0, 0, 0), (1.0, 0.02, 0.7))])
    sv, sf = subdivided(*subdivided(v, f))
    jit = sv + np.random.default_rng(1).normal(0, 0.003, sv.shape)
    slab = boxes([((0, 0, 0), (1.0, 0.3, 0.7))])
    sigs = [signature(*quantized(v, f)), signature(*quantized(jit, sf)), signature(*slab)]
    assert find_groups(sigs, ["a", "b", "c"]).group.tolist() == [0, 0, 2]


def test_the_check_slides_an_axis_whose_box_end_moved(monkeypatch):
    from bptdata import nearcheck

    v, f = lamp()
    antenna = boxes([((0.49, 1.7, 0.49), (0.51, 1.85, 0.51))])  # the box grows 9% along y
    grown = (np.concatenate([v, antenna[0]]), np.concatenate([f, antenna[1] + len(v)]))
    a, b = signature(*quantized(v, f)), signature(*quantized(*grown))
    score = similarity(a.voxels[0], b.voxels[0], a.aspect[0], b.aspect[0])
    assert score >= 0.9
    assert (
        similarities(a.voxels + b.voxels, np.concatenate([a.aspect, b.aspect]), [[0, 1]]) == score
    )
    monkeypatch.setattr(nearcheck, "_ALIGN", nearcheck._ALIGN[:1])  # the identity alone
    assert similarity(a.voxels[0], b.voxels[0], a.aspect[0], b.aspect[0]) < 0.9
