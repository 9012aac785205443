"""Training throughput of the paper-size model on one GPU: tokens/s, peak memory, MFU.

Synthetic tokens and points (no dataset needed), bf16 autocast, fused AdamW, the same
forward/backward/step as ``bptdata.train.loop``. Also times KV-cache decoding (the sampler's loop
without the grammar). Run on the GPU machine:

    python bench/gpu_train.py                          # paper config, batch 2 x 9600 tokens
    python bench/gpu_train.py --grad-checkpoint        # if it does not fit
    python bench/gpu_train.py --compile --batch 4 --seq 4800
    python bench/gpu_train.py --device cpu --config tiny --seq 256 --steps 3   # smoke test

MFU counts 6 x (decoder + head parameters) FLOPs per token for the matmuls plus 12 x layers x
width x (sequence + latents) for self- and cross-attention (fwd + bwd), plus the point encoder,
against the GPU's dense bf16 peak (H100/H200 SXM: 989 TFLOP/s; pass --peak-tflops otherwise).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from bptdata.train.config import load_config
from bptdata.train.model import BOS, MeshTransformer

PEAK_BF16_TFLOPS = {
    "H100": 989.4,
    "H200": 989.4,
    "H800": 989.4,
    "A100": 312.0,
    "L40S": 362.0,
    "L40": 181.0,
    "A10": 125.0,
    "4090": 165.2,
}


def peak_tflops(device: torch.device, given: float | None) -> float | None:
    if given:
        return given
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    for key, value in PEAK_BF16_TFLOPS.items():
        if key in name:
            return value
    return None


def flops_per_token(model: MeshTransformer, seq: int) -> float:
    """Training FLOPs (fwd + bwd) per sequence token."""
    cfg = model.config

    def params(*prefixes):
        return sum(p.numel() for n, p in model.named_parameters() if n.startswith(prefixes))

    decoder = params("blocks", "head")
    # causal self-attention sees half the keys on average; cross-attention all the latents
    attn = 12 * cfg.n_layer * cfg.n_embd * (seq / 2 + cfg.num_latents)
    # the encoder runs once per sequence: its point embedding and key/value projection over
    # every point, the rest over the latents; spread over the sequence's tokens
    per_point = params("encoder.embed", "encoder.cross.kv")
    per_latent = params("encoder", "cond") - per_point
    enc = 6 * (per_point * cfg.num_points + per_latent * cfg.num_latents) / seq
    return 6 * decoder + attn + enc


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", default="paper")
    ap.add_argument("--batch", type=int, default=2, help="sequences per step (paper: 2 per GPU)")
    ap.add_argument("--seq", type=int, default=9600, help="tokens per sequence (paper: up to 9600)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--grad-checkpoint", action="store_true")
    ap.add_argument("--peak-tflops", type=float)
    ap.add_argument("--decode-tokens", type=int, default=256, help="KV-cache decode steps timed")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()

    dev = torch.device(args.device)
    mcfg, tcfg = load_config(args.config)
    mcfg.grad_checkpoint = args.grad_checkpoint
    seq = min(args.seq, mcfg.block_size - 1)
    torch.manual_seed(0)
    if dev.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.cuda.reset_peak_memory_stats(dev)
    model = MeshTransformer(mcfg).to(dev)
    opt = torch.optim.AdamW(
        model.parameters(), lr=tcfg.lr, betas=(tcfg.beta1, tcfg.beta2), fused=dev.type == "cuda"
    )
    step_model = torch.compile(model) if args.compile else model
    bf16 = dev.type == "cuda"
    g = torch.Generator(device="cpu").manual_seed(0)
    idx = torch.randint(0, 5120, (args.batch, seq + 1), generator=g)
    idx[:, 0] = BOS
    inp, tgt = idx[:, :-1].to(dev), idx[:, 1:].to(dev)
    points = torch.randn(args.batch, mcfg.num_points, 6, generator=g).to(dev)

    def step():
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            _, loss = step_model(inp, points, tgt)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        return loss

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    try:
        for _ in range(args.warmup):
            step()
    except torch.cuda.OutOfMemoryError:
        raise SystemExit(
            f"out of memory at batch {args.batch} x {seq}: try --grad-checkpoint or a smaller --batch"
        ) from None
    sync()
    t0 = time.perf_counter()
    for _ in range(args.steps):
        loss = step()
    sync()
    dt = (time.perf_counter() - t0) / args.steps
    tokens_s = args.batch * seq / dt
    peak = peak_tflops(dev, args.peak_tflops)
    fpt = flops_per_token(model, seq)
    result = {
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "config": args.config,
        "params_M": round(model.num_params() / 1e6, 1),
        "batch": args.batch,
        "seq": seq,
        "precision": "bf16 autocast" if bf16 else "fp32",
        "compile": args.compile,
        "grad_checkpoint": args.grad_checkpoint,
        "step_s": round(dt, 4),
        "tokens_per_s": round(tokens_s),
        "loss": round(float(loss.detach()), 4),
        "model_tflops_per_s": round(fpt * tokens_s / 1e12, 2),
        "mfu": round(fpt * tokens_s / (peak * 1e12), 4) if peak else None,
        "peak_memory_GiB": round(torch.cuda.max_memory_allocated(dev) / 2**30, 2)
        if dev.type == "cuda"
        else None,
    }

    # KV-cache decoding, as the sampler runs it (batch 1 and 8)
    model.eval()
    for b in (1, 8):
        n = min(args.decode_tokens, mcfg.block_size - 2)
        with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            cond = model.encode_points(points[:1].expand(b, -1, -1))
            cache = model.new_cache(b, n + 1, dtype=cond.dtype)
            tok = torch.zeros((b, 0), dtype=torch.long, device=dev)  # the model puts BOS first
            sync()
            t0 = time.perf_counter()
            for _ in range(n):
                tok = model.step(tok, cond, cache).argmax(-1, keepdim=True)
            sync()
        result[f"decode_tokens_per_s_batch{b}"] = round(b * n / (time.perf_counter() - t0))
    print(json.dumps(result, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)


if __name__ == "__main__":
    main()
