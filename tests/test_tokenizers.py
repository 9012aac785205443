"""The comparison tokenizers (vanilla, block-only, AMT, BPT) and AVD@t on hand-checked meshes."""

from __future__ import annotations

import numpy as np
import pytest

from bptdata.codec import encode, patches
from bptdata.stats.shard import zyx_order
from bptdata.tokenizers import (
    amt,
    avd,
    avd_curve,
    avd_sums,
    block_only,
    bpt,
    bpt_points,
    tokenize,
    vanilla,
)

from .conftest import GOLDEN, golden_paths, need_shared


def strip(n: int):
    """A triangle strip of n faces (i, i+1, i+2) over n + 2 vertices in one block."""
    v = np.stack([np.arange(n + 2), np.arange(n + 2) % 2, np.zeros(n + 2)], 1).astype(np.int16)
    f = np.stack([np.arange(n), np.arange(n) + 1, np.arange(n) + 2], 1)
    return v, f


def fan(n: int, centre_first: bool):
    """An open fan of n faces around one centre; the centre is vertex 0 or vertex n + 1."""
    c = 0 if centre_first else n + 1
    rim = np.arange(1, n + 2) if centre_first else np.arange(0, n + 1)
    f = np.stack([np.full(n, c), rim[:-1], rim[1:]], 1)
    ang = np.linspace(0, np.pi, n + 1)
    pts = np.zeros((n + 2, 3))
    pts[rim] = np.stack([60 + 40 * np.cos(ang), 60 + 40 * np.sin(ang), np.full(n + 1, 5)], 1)
    pts[c] = (60, 60, 5)
    return np.round(pts).astype(np.int16), f


# ---------------------------------------------------------------------------- AMT


def test_amt_strip_costs_one_vertex_per_face():
    v, f = strip(4)
    t = amt(v, f)
    # first face 3 vertices, then one per face, no separator: 3 * (4 + 2) coordinates
    assert t.num_tokens == 18
    assert t.order.tolist() == [0, 1, 2, 3, 4, 5]
    assert t.tokens.tolist() == v[[0, 1, 2, 3, 4, 5]].reshape(-1).tolist()
    assert t.num_tokens / (9 * len(f)) == 0.5


def test_amt_fan_depends_on_which_corner_is_smallest():
    # centre largest: faces sorted (r_i, r_i+1, c). From (r0, r1, c) the last two (r1, c) close
    # (r1, r2, c), then (c, r2) closes (r2, r3, c), then (r2, r3) closes nothing: a run covers
    # three faces, then a separator
    v, f = fan(5, centre_first=False)
    t = amt(v, f)
    assert t.order.tolist() == [0, 1, 6, 2, 3, 3, 4, 6, 5]
    assert t.num_tokens == 3 * 9 + 1
    assert t.tokens.tolist().count(128) == 1
    # centre smallest: the last two (r_i, r_i+1) never close another face: separators throughout
    v, f = fan(5, centre_first=True)
    t = amt(v, f)
    assert t.num_tokens == 9 * 5 + 4  # 3 vertices per face, 4 separators
    assert t.tokens.tolist().count(128) == 4
    assert t.order.tolist() == [0, 1, 2, 0, 2, 3, 0, 3, 4, 0, 4, 5, 0, 5, 6]


def test_amt_takes_the_smallest_third_vertex_then_restarts_at_first_unvisited():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 2, 2]], np.int16)
    f = np.array([[0, 1, 2], [1, 2, 4], [1, 2, 3]])  # edge (1, 2) shared by three faces
    t = amt(v, f)
    assert t.order.tolist() == [0, 1, 2, 3, 1, 2, 4]
    assert t.num_tokens == 7 * 3 + 1
    sep = t.tokens.tolist().index(128)
    assert sep == 12  # after vertices 0, 1, 2, 3


def test_amt_empty_and_single_face():
    v, f = strip(1)
    assert amt(v, f).num_tokens == 9
    assert amt(v, np.zeros((0, 3), int)).num_tokens == 0


# ---------------------------------------------------------------------------- block only


def test_block_only_stream_exactly():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 17], [20, 0, 0]], np.int16)
    f = np.array([[0, 1, 2], [1, 2, 3]])
    t = block_only(v, f)
    # vertex sequence 0 1 2 | 1 2 3, blocks 0 0 1 | 0 1 64: a block token before all but one
    o = [0, 256, 1, 1024]
    expect = [0, 512 + o[0], 512 + o[1], 1, 512 + o[2], 0, 512 + o[1], 1, 512 + o[2]]
    expect += [64, 512 + o[3]]
    assert t.tokens.tolist() == expect
    assert t.order.tolist() == [0, 1, 2, 1, 2, 3]


def test_block_only_one_block_strip():
    v, f = strip(6)
    t = block_only(v, f)
    assert t.num_tokens == 3 * 6 + 1  # one block token, then offsets only


def test_vanilla():
    v, f = strip(3)
    t = vanilla(v, f)
    assert t.num_tokens == 27
    assert t.tokens.tolist() == v[f.reshape(-1)].reshape(-1).tolist()


# ---------------------------------------------------------------------------- BPT


def test_bpt_order_is_the_patches():
    v, f = fan(6, centre_first=True)
    t = bpt(v, f)
    assert t.tokens.tolist() == encode(v, f).tolist()
    assert t.order.tolist() == [x for p in patches(f) for x in p]
    np.testing.assert_array_equal(bpt_points(t.tokens), v[t.order])


def test_bpt_points_rejects_offset_first():
    with pytest.raises(ValueError, match="before any block"):
        bpt_points(np.array([600, 0, 700]))


def test_golden_bpt_points_match_patches():
    need_shared()
    for rel in golden_paths()[:20]:
        g = np.load(GOLDEN / f"{rel}.npz")
        order = [x for p in patches(g["faces"]) for x in p]
        np.testing.assert_array_equal(bpt_points(g["tokens"]), g["vertices"][order])
        toks = tokenize(g["vertices"], g["faces"], tokens=g["tokens"])
        assert toks["bpt"].order.tolist() == order
        assert toks["vanilla"].num_tokens == 9 * len(g["faces"])


def test_zyx_order_keeps_the_mesh():
    v, f = fan(4, centre_first=True)
    zv, zf = zyx_order(v, f)
    assert sorted(map(tuple, v[f].reshape(-1, 3).tolist())) == sorted(
        map(tuple, zv[zf].reshape(-1, 3).tolist())
    )
    zv = zv.astype(np.int64)
    key = zv[:, 2] * 1_000_000 + zv[:, 1] * 1000 + zv[:, 0]
    assert (np.diff(key) > 0).all()


# ---------------------------------------------------------------------------- AVD


def test_avd_hand_computed():
    p = np.array([[0, 0, 0], [3, 0, 0], [3, 4, 0], [0, 4, 0]])
    sums, counts = avd_sums(p, max_t=5)
    # lag 1: 3 + 4 + 3; lag 2: 5 + 5 (diagonals); lag 3: 4
    np.testing.assert_allclose(sums, [10, 10, 4, 0, 0])
    assert counts.tolist() == [3, 2, 1, 0, 0]
    np.testing.assert_allclose(avd(p, 5), [10 / 3, 20 / 5, 24 / 6, 24 / 6, 24 / 6])
    assert np.isnan(avd(p[:1], 2)).all()


@pytest.mark.parametrize("n", [40, 700])  # the gather path and the per-lag path
def test_avd_matches_brute_force(n):
    rng = np.random.default_rng(n)
    p = rng.integers(0, 128, size=(n, 3))
    t = 64
    brute = np.zeros(t)
    pairs = np.zeros(t)
    for i in range(len(p)):
        for k in range(1, t + 1):
            if i - k >= 0:
                brute[k - 1] += np.linalg.norm(p[i] - p[i - k])
                pairs[k - 1] += 1
    s, c = avd_sums(p, t)
    np.testing.assert_allclose(s, brute)
    assert c.tolist() == pairs.tolist()
    np.testing.assert_allclose(avd_curve(s, c), np.cumsum(brute) / np.cumsum(pairs))
    s2, _ = avd_sums(p, t, gather_below=10**9 if n > 500 else 0)  # the other path
    np.testing.assert_allclose(s2, s)
