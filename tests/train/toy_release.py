"""A toy release-architecture run and file made here (no ../shared): the real writers, tiny."""

from __future__ import annotations

from pathlib import Path

import torch

from bptdata.train.checkpoint import save_checkpoint
from bptdata.train.export import export_release
from bptdata.train.release import ReleaseConfig, ReleaseModel

#: a release architecture a few hundred kilobytes big
TOY = ReleaseConfig(
    dim=32,
    depth=1,
    heads=2,
    dim_head=16,
    max_seq_len=64,
    mem_kv=2,
    enc_width=64,
    enc_heads=1,
    enc_latents=8,
    enc_layers=1,
    enc_decoder_layers=1,
    enc_embed_dim=8,
    cond_dim=32,
    num_freqs=2,
    num_points=64,
)


def toy_release_run(out: Path, seed: int = 0) -> Path:
    """A run folder holding one checkpoint (step 1) of a freshly initialized toy release model."""
    torch.manual_seed(seed)
    model = ReleaseModel(TOY)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad])
    meta = {"model": TOY.to_dict(), "train": {}, "data": {"manifest_sha256": ""}}
    out.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, 1, model, opt, {"skipped": 0}, meta)
    return out


def toy_release_file(path: Path) -> Path:
    """A release file of the toy model, as export writes it."""
    run = toy_release_run(path.parent / (path.stem + "-run"))
    return export_release(run, path)
