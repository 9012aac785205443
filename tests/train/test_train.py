"""The trainer: data stream splits and skips, augmentation, checkpoints, resume, DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from torch.utils.data import DataLoader  # noqa: E402

from bptdata.codec import decode, triangles_to_mesh  # noqa: E402
from bptdata.dataset import iter_records  # noqa: E402
from bptdata.quantize import dequantize  # noqa: E402
from bptdata.train.checkpoint import load_checkpoint  # noqa: E402
from bptdata.train.config import TrainConfig  # noqa: E402
from bptdata.train.data import TokenStream, augment_scale, is_val  # noqa: E402
from bptdata.train.loop import lr_at, train  # noqa: E402
from bptdata.train.model import BOS, EOS, IGNORE, PAD, ModelConfig  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # train_helpers
from train_helpers import (  # noqa: E402
    make_train_dataset,
    one_torch_thread,
    small_meshes,
    tiny_config,
)

one_torch_thread()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    # 2 shards x 2 row groups of 2 rows: enough groups for 4 readers
    out = tmp_path_factory.mktemp("train-data")
    return make_train_dataset(out, small_meshes(), num_points=300, shards=2, row_group_size=2)


def stream(
    data,
    split="train",
    block_size=10000,
    num_points=16,
    rank=0,
    world=1,
    skip=0,
    repeat=None,
    **train,
):
    """A TokenStream of the train settings ``train`` (TrainConfig's defaults else)."""
    model = ModelConfig(block_size=block_size, num_points=num_points)
    return TokenStream(data, model, TrainConfig(**train), split, rank, world, skip, repeat)


def _uids(batches):
    return [u for b in batches for u in b["uids"]]


def test_batches_layout(data):
    ds = stream(data, num_points=100, batch_tokens=200, shuffle=False, repeat=False)
    rows = {r["uid"]: r for r in iter_records(data, columns=["uid", "tokens"])}
    n = 0
    for b in ds:
        B, T = b["idx"].shape
        assert b["points"].shape == (B, 100, 6)
        assert B == 1 or B * T <= 200  # the token budget, padded size counted
        for i, uid in enumerate(b["uids"]):
            tokens = rows[uid]["tokens"]
            L = len(tokens) + 1
            assert b["idx"][i, 0] == BOS and (b["idx"][i, 1:L].numpy() == tokens).all()
            assert (b["targets"][i, : L - 1].numpy() == tokens).all() and b["targets"][
                i, L - 1
            ] == EOS
            assert (b["idx"][i, L:] == PAD).all() and (b["targets"][i, L:] == IGNORE).all()
        n += B
    assert n == 8


@pytest.mark.parametrize("world,workers", [(2, 2), (3, 1), (4, 1)])
def test_readers_split_without_overlap(data, world, workers):
    seen = []
    for rank in range(world):
        ds = stream(data, rank=rank, world=world, repeat=False)
        loader = DataLoader(ds, batch_size=None, num_workers=workers)
        seen.append(_uids(loader))
    flat = [u for s in seen for u in s]
    assert len(flat) == len(set(flat)) == 8  # every row once, no reader overlaps another
    assert all(seen), "every rank got rows"


def test_val_split_by_uid(data):
    uids = [r["uid"] for r in iter_records(data, columns=["uid"])]
    frac = 0.4
    val = {u for u in uids if is_val(u, frac)}
    assert 0 < len(val) < len(uids)
    assert all(is_val(u, frac) for u in val)  # stable
    tr = _uids(stream(data, "train", val_fraction=frac, repeat=False))
    va = _uids(stream(data, "val", val_fraction=frac))
    assert set(va) == val and set(tr) == set(uids) - val
    assert not is_val(uids[0], 0.0)


def test_skip_resumes_the_same_stream(data):
    def batches(skip):
        ds = stream(data, batch_tokens=150, shuffle_buffer=4, augment=True, skip=skip, seed=3)
        it = iter(DataLoader(ds, batch_size=None, num_workers=2))
        return [next(it) for _ in range(9 - skip)]

    full, tail = batches(0), batches(4)
    assert [b["uids"] for b in full[4:]] == [b["uids"] for b in tail]
    for a, b in zip(full[4:], tail):
        assert torch.equal(a["idx"], b["idx"]) and torch.equal(a["points"], b["points"])


def test_augment_moves_points_with_the_mesh(data):
    rec = next(iter_records(data))
    scale = np.array([1.05, 0.95, 1.02])
    tokens, pts, nrm = augment_scale(
        rec["vertices"], rec["faces"], rec["points"], rec["normals"], scale
    )
    tri = decode(tokens)  # the re-tokenized stream decodes
    assert len(tri) == len(rec["faces"])
    assert np.abs(pts).max() <= 1.0 and np.allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-4)
    # the moved points lie on the re-quantized mesh (within a quantization cell)
    v, f = triangles_to_mesh(tri)
    dist = _distance_to_faces(pts[:300], dequantize(v)[f])
    assert dist.max() < 2.0 / 128
    # ... and not on the mesh they came from when the scale is undone (a real move)
    assert _distance_to_faces(rec["points"][:300], dequantize(v)[f]).max() > 4.0 / 128


def _distance_to_faces(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the nearest triangle whose interior it projects into."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]  # (F, 3)
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    d = np.einsum("nfk,fk->nf", points[:, None] - a[None], n)  # (N, F) signed plane distance
    proj = points[:, None] - d[..., None] * n[None]  # (N, F, 3)
    inside = np.ones(d.shape, dtype=bool)
    for p0, p1 in ((a, b), (b, c), (c, a)):  # same side of each edge as the normal says
        s = np.einsum("nfk,fk->nf", np.cross(p1 - p0, proj - p0[None]), n)
        inside &= s >= -1e-4
    return np.where(inside, np.abs(d), np.inf).min(axis=1)


def test_lr_schedule():
    cfg = TrainConfig(lr=1e-3, warmup_steps=10, max_steps=110, min_lr_ratio=0.1)
    assert lr_at(0, cfg) == pytest.approx(1e-4) and lr_at(9, cfg) == pytest.approx(1e-3)
    assert lr_at(60, cfg) == pytest.approx(0.55e-3) and lr_at(110, cfg) == pytest.approx(1e-4)


def test_checkpoint_and_meta(data, tmp_path):
    r = train(data, tmp_path, tiny_config(max_steps=3, ckpt_every=2), log=lambda s: None)
    assert r["step"] == 3 and len(r["losses"]) == 3 and all(np.isfinite(r["losses"]))
    names = sorted(p.name for p in tmp_path.iterdir())
    for step in (2, 3):
        assert f"model_{step:06d}.pt" in names and f"meta_{step:06d}.json" in names
        assert f"state_{step:06d}.pt" in names and f"rng_{step:06d}_0.pt" in names
    meta = json.loads((tmp_path / "meta_000003.json").read_text())
    from bptdata.dataset import manifest_sha256

    assert meta["data"]["manifest_sha256"] == manifest_sha256(data)
    assert meta["vocab"]["size"] == 5120 and meta["vocab"]["eos"] == 5120
    assert meta["max_len"] == 160 and meta["model"]["n_embd"] == 64
    for name in ("model_000003.pt", "state_000003.pt", "rng_000003_0.pt"):
        torch.load(tmp_path / name, weights_only=True)  # no pickled objects
    model, meta2 = load_checkpoint(tmp_path)
    assert meta2["step"] == 3 and model.config.block_size == 160
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2, 3]


def test_resume_gives_the_same_losses(data, tmp_path):
    # augmentation, a shuffle buffer and two loader workers: the stream must be restored too
    cfg = tiny_config(
        max_steps=8, augment=True, shuffle_buffer=4, num_workers=2, batch_tokens=300, dropout=None
    )
    cfg["train"].pop("dropout")
    cfg["model"]["dropout"] = 0.1  # RNG state matters
    full = train(data, tmp_path / "full", cfg, log=lambda s: None)["losses"]
    first = train(data, tmp_path / "cut", cfg, stop_after=4, log=lambda s: None)
    assert first["step"] == 4
    rest = train(data, tmp_path / "cut", cfg, resume=True, log=lambda s: None)
    assert rest["step"] == 8
    assert first["losses"] == pytest.approx(full[:4], rel=1e-6)
    assert rest["losses"] == pytest.approx(full[4:], rel=1e-5)


def test_resume_refuses_other_data(data, tmp_path):
    train(data, tmp_path / "run", tiny_config(max_steps=1), log=lambda s: None)
    other = make_train_dataset(tmp_path / "other", dict(list(small_meshes().items())[:3]), 64)
    with pytest.raises(Exception, match="manifest sha256 differs"):
        train(other, tmp_path / "run", tiny_config(max_steps=2), resume=True, log=lambda s: None)


def test_resume_refuses_other_train_settings(data, tmp_path):
    train(data, tmp_path / "run", tiny_config(max_steps=1), log=lambda s: None)
    changed = tiny_config(max_steps=2, seed=7, val_fraction=0.5)
    with pytest.raises(ValueError, match="seed, val_fraction"):
        train(data, tmp_path / "run", changed, resume=True, log=lambda s: None)
    # a longer schedule is what resume is for
    more = train(data, tmp_path / "run", tiny_config(max_steps=2), resume=True, log=lambda s: None)
    assert more["step"] == 2


def test_rows_too_long_for_the_context_fail_instead_of_spinning(data):
    # every row is longer than 8 tokens: the reader must say so, not cycle epochs forever
    ds = stream(data, batch_tokens=150, block_size=8, shuffle=False)
    with pytest.raises(Exception, match="0 train rows that fit the context"):
        next(iter(ds))


def test_non_finite_steps_are_skipped(data, tmp_path, monkeypatch):
    import bptdata.train.model as tr

    real = tr.MeshTransformer.forward
    calls = {"n": 0}

    def poisoned(self, *a, **k):
        logits, loss = real(self, *a, **k)
        calls["n"] += 1
        return logits, loss * float("nan") if calls["n"] == 2 else loss

    monkeypatch.setattr(tr.MeshTransformer, "forward", poisoned)
    r = train(data, tmp_path, tiny_config(max_steps=4), log=lambda s: None)
    model, _ = load_checkpoint(tmp_path)
    assert all(torch.isfinite(p).all() for p in model.parameters())  # the NaN step did nothing
    state = torch.load(tmp_path / "state_000004.pt", weights_only=True)
    assert state["skipped"] == 1 and np.isnan(r["losses"][1])


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_ranks_match_one(data, tmp_path):
    """2 gloo ranks with half the token budget each give the losses of 1 rank (same batch)."""
    # 8 rows: one rank takes all 8 per step, each of two ranks its 4 (a batch never passes
    # max_batch rows; the token budget is not what limits it)
    cfg = tiny_config(max_steps=4, shuffle=False, batch_tokens=4096, max_batch=8)
    one = train(data, tmp_path / "one", cfg, log=lambda s: None)["losses"]
    cfg_file = tmp_path / "ddp.toml"
    lines = [f'base = "{cfg.pop("base")}"']
    for table, values in cfg.items():
        lines.append(f"[{table}]")
        half = {**values, "max_batch": 4} if table == "train" else values
        lines += [f"{k} = {json.dumps(v)}" for k, v in half.items()]
    cfg_file.write_text("\n".join(lines) + "\n")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        str(_free_port()),
        "-m",
        "bptdata.cli",
        "train",
        str(data),
        "--out",
        str(tmp_path / "two"),
        "--config",
        str(cfg_file),
        "--device",
        "cpu",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = [json.loads(x)["loss"] for x in (tmp_path / "two" / "log.jsonl").read_text().splitlines()]
    meta = json.loads((tmp_path / "two" / "meta_000004.json").read_text())
    assert meta["world_size"] == 2
    assert two == pytest.approx(one, rel=1e-4)
    assert (tmp_path / "two" / "rng_000004_1.pt").exists()


def test_validation_loss_on_held_out_uids(data, tmp_path):
    lines = []
    r = train(
        data, tmp_path, tiny_config(max_steps=2, val_fraction=0.4, val_every=1), log=lines.append
    )
    assert r["val_loss"] is not None and np.isfinite(r["val_loss"]) and r["val_loss"] > 0
    assert sum("val loss" in x for x in lines) == 2  # after each step, val_every = 1
    meta = json.loads((tmp_path / "meta_000002.json").read_text())
    assert meta["val_loss"] == pytest.approx(r["val_loss"])
