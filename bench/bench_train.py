"""CPU training throughput of the tiny config: the model step alone, and ``train`` end to end.

    python bench/bench_train.py            # the figures of docs/performance.md
    python bench/bench_train.py --steps 50 --threads 1

Prints tokens/s (scored tokens, BOS-to-EOS) for (a) forward + backward + AdamW on a synthetic
batch at the config's token budget, (b) ``bptdata.train.train`` on a small generated dataset with
its Parquet stream, point picking and batching, with and without online augmentation (per-axis
scale, re-quantize, re-tokenize), measured side by side in one run.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from train_helpers import make_train_dataset  # noqa: E402

from bptdata.train import load_config, train  # noqa: E402
from bptdata.train.model import BOS, MeshTransformer  # noqa: E402


def meshes() -> dict:
    """Twelve meshes of 80-1280 faces (about 250-3000 tokens)."""
    out = {}
    for i in range(4):
        out[f"sphere{i}"] = trimesh.creation.icosphere(subdivisions=1 + i % 3)
        out[f"torus{i}"] = trimesh.creation.torus(1.0, 0.2 + 0.1 * i, 16 + 4 * i, 8)
        out[f"capsule{i}"] = trimesh.creation.capsule(1.0 + i, 0.5, count=[10 + 2 * i, 10])
    return out


def model_step(config: str, steps: int) -> float:
    mcfg, tcfg = load_config(config)
    torch.manual_seed(0)
    model = MeshTransformer(mcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, betas=(tcfg.beta1, tcfg.beta2))
    seq = min(mcfg.block_size - 1, 512)
    batch = max(1, tcfg.batch_tokens // seq)
    idx = torch.randint(0, 5120, (batch, seq + 1))
    idx[:, 0] = BOS
    points = torch.randn(batch, mcfg.num_points, 6)
    for i in range(steps + 2):
        if i == 2:
            t0 = time.perf_counter()
        _, loss = model(idx[:, :-1], points, idx[:, 1:])
        loss.backward()
        opt.step()
        opt.zero_grad()
    return batch * seq * steps / (time.perf_counter() - t0)


def end_to_end(data: Path, config: str, steps: int, augment: bool) -> float:
    cfg = load_config(config)
    run = Path(tempfile.mkdtemp(prefix="bench-run-"))
    raw = {
        "base": "tiny",  # every field is set below: the base only has to be named
        "model": vars(cfg[0]),
        "train": {
            **vars(cfg[1]),
            "augment": augment,
            "val_fraction": 0.0,
            "log_every": 10**9,
            "ckpt_every": 10**9,
        },
    }
    try:
        t0 = time.perf_counter()
        train(data, run, raw, max_steps=steps, log=lambda s: None)
        dt = time.perf_counter() - t0
        tokens = sum(json.loads(x)["tokens"] for x in (run / "log.jsonl").read_text().splitlines())
    finally:
        shutil.rmtree(run, ignore_errors=True)
    return tokens / dt


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench-train-"))
    try:
        data = make_train_dataset(tmp / "data", meshes(), num_points=4096)
        mcfg, tcfg = load_config(args.config)
        print(
            f"config {args.config}: {MeshTransformer(mcfg).num_params() / 1e6:.2f}M params, "
            f"budget {tcfg.batch_tokens} tokens/step, {args.threads} torch thread(s)"
        )
        end_to_end(data, args.config, 2, True)  # warm up: first-call imports and allocations
        print(f"model step (synthetic)     {model_step(args.config, args.steps):>10,.0f} tokens/s")
        print(
            f"train() end to end         {end_to_end(data, args.config, args.steps, False):>10,.0f} tokens/s"
        )
        print(
            f"train() with augmentation  {end_to_end(data, args.config, args.steps, True):>10,.0f} tokens/s"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
