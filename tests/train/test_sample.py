"""The sampler: the grammar mask, 100% strict decodes under random logits, inputs, and a tiny
model that learns its meshes and samples them back (the whole chain)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from bptdata.codec import decode, encode, face_set, mesh_triangles  # noqa: E402
from bptdata.quantize import preprocess  # noqa: E402
from bptdata.train.eval import evaluate  # noqa: E402
from bptdata.train.loop import train  # noqa: E402
from bptdata.train.model import EOS, ModelConfig  # noqa: E402
from bptdata.train.sampler import Grammar, generate, input_points, sample  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # train_helpers
from train_helpers import (  # noqa: E402
    make_train_dataset,
    one_torch_thread,
    small_meshes,
    tiny_config,
    write_meshes,
)

one_torch_thread()

WIDTH = ModelConfig().vocab_out


def _streams():
    import trimesh

    meshes = list(small_meshes().values()) + [
        trimesh.creation.icosphere(subdivisions=2),
        trimesh.creation.torus(1.0, 0.3, major_sections=12, minor_sections=6),
        trimesh.creation.capsule(1.0, 0.5, count=[8, 8]),
    ]
    for m in meshes:
        q = preprocess(np.asarray(m.vertices), np.asarray(m.faces))
        yield encode(q.vertices, q.faces)


def test_grammar_allows_every_encoded_stream():
    for tokens in _streams():
        g = Grammar(remaining=len(tokens) + 1)
        for pos, tok in enumerate(tokens.tolist()):
            assert g.allowed(WIDTH)[tok], f"token {tok} at {pos} masked in a real stream"
            g.push(tok)
        assert g.allowed(WIDTH)[EOS]


def test_grammar_masks():
    g = Grammar(remaining=100)
    m = g.allowed(WIDTH)
    assert m[:512].all() and not m[512:].any()  # a stream opens with a plain block
    g.push(0)
    m = g.allowed(WIDTH)
    assert m[512:4608].all() and not m[:512].any() and not m[4608:].any()  # block -> offset
    g.push(512 + 5)  # vertex (0, 0, 5)
    m = g.allowed(WIDTH)
    assert not m[512 + 5] and not m[EOS] and not m[4608:5120].any()  # repeat; patch of 1
    g.push(512 + 6)
    m = g.allowed(WIDTH)
    assert not m[512 + 5] and not m[512 + 6]  # centre and previous vertex
    g.push(512 + 7)
    m = g.allowed(WIDTH)
    assert m[EOS] and m[4608:5120].all() and not m[5121:].any()


def test_grammar_finishes_within_the_limit():
    g = Grammar(remaining=5)  # the shortest stream: block, 3 offsets, EOS
    assert g.allowed(WIDTH)[:512].all()
    g.push(3)
    g.push(600)
    m = g.allowed(WIDTH)  # 3 slots left: two more vertices and EOS; no room for a block
    assert not m[:512].any() and m[601:4608].all() and not m[600] and not m[EOS]
    g.push(601)
    m = g.allowed(WIDTH)
    assert not m[:512].any() and m[602] and not m[600] and not m[601] and not m[EOS]
    g.push(602)
    m = g.allowed(WIDTH)  # one slot: only EOS
    assert m[EOS] and m.sum() == 1
    g.push(EOS)
    assert g.done


class RandomLogits:
    """A stand-in model with random logits: the grammar alone must keep streams decodable."""

    def __init__(self, block_size=200, seed=0, eos_boost=0.0):
        self.config = ModelConfig(block_size=block_size)
        self.max_codes = block_size - 1  # the longest stream, EOS included
        self.g = torch.Generator().manual_seed(seed)
        self.eos_boost = eos_boost

    def encode_points(self, points):
        return torch.zeros(points.shape[0], 1, 1)

    def new_cache(self, batch, max_len=None, dtype=None):
        return None

    def step(self, idx, cond, cache):
        logits = torch.randn(idx.shape[0], WIDTH, generator=self.g) * 3.0
        logits[:, EOS] += self.eos_boost
        return logits


@pytest.mark.parametrize(
    "boost,top_k,top_p,temperature",
    [(0.0, None, None, 1.0), (6.0, 50, 0.95, 0.7), (3.0, 5, None, 0.0)],
)
def test_random_logits_always_decode(boost, top_k, top_p, temperature):
    model = RandomLogits(block_size=120, eos_boost=boost)
    streams = generate(model, torch.zeros(100, 8, 6), None, temperature, top_k, top_p, seed=1)
    assert len(streams) == 100
    for s in streams:
        assert 4 <= len(s) <= 118 and s.max() < 5120
        tri = decode(s)  # strict: raises on anything malformed
        assert len(tri) >= 1
    if boost >= 6:  # EOS comes early and at valid places
        assert np.median([len(s) for s in streams]) < 60


def test_input_points(tmp_path):
    paths = write_meshes(tmp_path, {"cube": small_meshes()["cube"]})
    pts = input_points(paths[0], 512, seed=0)
    assert pts.shape == (512, 6) and np.abs(pts[:, :3]).max() <= 1.0
    assert np.allclose(np.linalg.norm(pts[:, 3:], axis=1), 1.0, atol=1e-5)
    assert np.abs(pts[:, :3]).max(axis=0).max() > 0.9  # the box fills the normalized frame
    cloud = np.random.default_rng(0).normal(size=(2000, 3)) * [3, 1, 1] + 10
    np.save(tmp_path / "cloud.npy", cloud)
    p = input_points(tmp_path / "cloud.npy", 256)
    assert p.shape == (256, 6) and np.abs(p[:, :3]).max() <= 0.96
    np.save(tmp_path / "bad.npy", np.zeros((10, 4)))
    with pytest.raises(ValueError, match="bad.npy"):
        input_points(tmp_path / "bad.npy", 16)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """A tiny model trained on six small meshes until it knows them (the chain's test run)."""
    root = tmp_path_factory.mktemp("learn")
    names = ["cone", "cube", "ico", "octa", "slab", "tet"]
    meshes = {k: v for k, v in small_meshes().items() if k in names}
    make_train_dataset(root / "data", meshes, num_points=512)
    refs = write_meshes(root / "ref", meshes)
    cfg = tiny_config(max_steps=200, lr=3e-3, warmup_steps=10, max_batch=12)
    r = train(root / "data", root / "run", cfg, log=lambda s: None)
    return root, refs, meshes, r


@pytest.mark.slow
def test_tiny_model_learns_and_samples_back(learned):
    root, refs, meshes, r = learned
    assert r["losses"][-1] < 0.1 < r["losses"][0]
    rows = sample(root / "run", refs, root / "gen", temperature=0.0, log=lambda s: None)
    assert [row["error"] for row in rows] == [None] * len(refs)
    ev = evaluate(root / "gen", root / "ref", num_points=2048)
    cd = {row["name"]: row["chamfer"] for row in ev["rows"]}
    assert set(cd) == set(meshes)
    # the noise floor of CD between two 2048-point samples of one of these meshes is ~0.1;
    # two different meshes of the set are >= 0.4 apart
    assert max(cd.values()) < 0.15, cd
    exact = 0
    for p in refs:
        q = preprocess(np.asarray(meshes[p.stem].vertices), np.asarray(meshes[p.stem].faces))
        import trimesh

        gen = trimesh.load(root / "gen" / f"{p.stem}.obj", process=False)
        want = face_set(mesh_triangles(q.vertices, q.faces))
        got = face_set(np.round((np.asarray(gen.vertices)[gen.faces] + 1) / 2 * 128 - 0.5))
        exact += got == want
    assert exact >= len(refs) - 1  # (nearly) every mesh comes back face for face
    summary = json.loads((root / "gen" / "samples.json").read_text())
    assert len(summary["samples"]) == len(refs)


def test_one_bad_input_never_loses_the_others(learned, tmp_path):
    root, refs, _, _ = learned
    bad = tmp_path / "broken.obj"
    bad.write_text("this is not a mesh\n")
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, input_points(refs[0], 600))
    rows = sample(
        root / "run", [bad, refs[1], cloud], tmp_path / "out", max_tokens=40, log=lambda s: None
    )
    assert rows[0]["error"] and rows[0]["output"] is None
    assert rows[1]["error"] is None and Path(rows[1]["output"]).name == f"{refs[1].stem}.obj"
    assert rows[2]["error"] is None and (tmp_path / "out" / "cloud.obj").exists()
    assert rows[1]["tokens"] <= 39
