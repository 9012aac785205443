"""The release architecture on the CPU: training steps and cached sampling; memory at 500M.

Each size runs in a fresh process so its peak resident memory is its own. A training step is
bptdata's (the trainer's batch call, AdamW, clipping) on one synthetic sequence; sampling is
the model's cached steps alone (the point encoder's time apart), then
:func:`bptdata.train.decoding.generate` end to end, grammar mask on and off (unconstrained
streams of random weights end early, at a random EOS). The sizes:
``small`` is ``shared/release/small.pt``'s; ``mid`` a 4-block, 256-wide decoder; the real model
is too slow for two CPU cores, so its GPU memory is estimated (``--estimate``): weights,
gradients and AdamW state counted exactly off the built model, activations of one block
measured (bytes saved for backward at full width and a shorter sequence, bf16 autocast) and
scaled to 9,600 tokens, the KV cache counted from its shape.

    python bench/bench_release.py                  # CPU figures of small and mid
    python bench/bench_release.py --estimate       # the 500M model's GPU memory
    python bench/bench_release.py --device cuda --size full --seq 9600 --grad-checkpoint  # GPU
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch
from gpu_train import peak_tflops  # bench/ is the script's folder: on sys.path

from bptdata.train.decoding import generate
from bptdata.train.model import BOS, EOS
from bptdata.train.release import ReleaseConfig, ReleaseModel

SIZES = {
    "small": dict(
        dim=64,
        depth=2,
        heads=4,
        max_seq_len=160,
        enc_width=48,
        enc_heads=4,
        enc_latents=16,
        enc_layers=2,
        enc_decoder_layers=1,
        enc_embed_dim=8,
        cond_dim=96,
    ),
    "mid": dict(
        dim=256,
        depth=4,
        heads=4,
        max_seq_len=2048,
        enc_width=192,
        enc_heads=4,
        enc_latents=64,
        enc_layers=2,
        enc_decoder_layers=1,
        enc_embed_dim=8,
        cond_dim=256,
    ),
    "full": {},
}
GiB = 2**30


def batch(cfg: ReleaseConfig, b: int, seq: int, points: int, dev):
    """A bptdata batch of random codes: BOS first, EOS-terminated targets."""
    g = torch.Generator().manual_seed(0)
    seqs = torch.randint(0, EOS, (b, seq + 1), generator=g)
    seqs[:, 0], seqs[:, -1] = BOS, EOS
    pts = torch.randn(b, points, 6, generator=g)
    return seqs[:, :-1].to(dev), seqs[:, 1:].to(dev), pts.to(dev)


def run_one(args) -> dict:
    """Train-step and sampling figures of one size, in this process."""
    dev = torch.device(args.device)
    cfg = ReleaseConfig(**SIZES[args.size], num_points=args.points)
    cfg.grad_checkpoint = args.grad_checkpoint
    seq = min(args.seq, cfg.max_seq_len - 1)
    torch.manual_seed(0)
    model = ReleaseModel(cfg).to(dev)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    idx, tgt, pts = batch(cfg, args.batch, seq, args.points, dev)
    cuda = dev.type == "cuda"

    def step():
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=cuda):
            _, loss = model(idx=idx, points=pts, targets=tgt)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)

    def sync():
        if cuda:
            torch.cuda.synchronize(dev)

    step()  # warm-up
    sync()
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step()
    sync()
    dt = (time.perf_counter() - t0) / args.steps
    out = {
        "size": args.size,
        "params_M": round(model.num_params() / 1e6, 1),
        "device": torch.cuda.get_device_name(dev) if cuda else f"cpu x{torch.get_num_threads()}",
        "train_batch_x_seq": f"{args.batch} x {seq}",
        "train_tokens_per_s": round(args.batch * seq / dt, 1),
    }
    peak = peak_tflops(dev, None)
    if peak:
        out["mfu"] = round(flops_per_token(model, seq) * args.batch * seq / dt / (peak * 1e12), 4)
    model.eval()
    if cuda:
        model.half()  # the authors' sampling precision
    n = min(args.decode_tokens, cfg.max_seq_len - 1)
    dtype = next(model.parameters()).dtype
    for b in (1, 8):
        p = pts[:1].expand(b, -1, -1).to(dtype)
        with torch.no_grad():  # the model alone: encoder once, then n cached steps
            sync()
            t0 = time.perf_counter()
            ctx = model.encode_points(p)
            sync()
            t1 = time.perf_counter()
            cache = model.new_cache(b, n + 1, dtype=ctx.dtype)
            tok = torch.zeros((b, 0), dtype=torch.long, device=dev)  # the start vector first
            for _ in range(n):
                tok = model.step(tok, ctx, cache).argmax(-1, keepdim=True)
            sync()
            t2 = time.perf_counter()
        out[f"encode_s_b{b}"] = round(t1 - t0, 3)
        out[f"decode_tokens_per_s_b{b}"] = round(b * n / (t2 - t1), 1)
        for grammar in (True, False):  # the sampler end to end: encoder, filters, grammar
            t0 = time.perf_counter()
            streams = generate(model, p, n, temperature=0.5, seed=0, grammar=grammar)
            sync()
            made = sum(len(s) + 1 for s in streams)
            key = f"generate_tokens_per_s_b{b}_{'grammar' if grammar else 'free'}"
            out[key] = round(made / (time.perf_counter() - t0), 1)
    if cuda:
        out["peak_gpu_GiB"] = round(torch.cuda.max_memory_allocated(dev) / GiB, 2)
    out["peak_rss_MiB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return out


def flops_per_token(model: ReleaseModel, seq: int) -> float:
    """Training FLOPs (fwd + bwd) per token: 6 x the decoder's and head's matmul parameters,
    attention scores and sums (causal: half the keys; cross: the context and memory slots),
    and the encoder once per sequence (input and key/value projections over every point)."""
    cfg = model.config

    def params(*prefixes):
        return sum(p.numel() for n, p in model.named_parameters() if n.startswith(prefixes))

    inner = cfg.heads * cfg.dim_head
    attn = 12 * cfg.depth * inner * (seq / 2 + cfg.enc_latents + 1 + cfg.mem_kv)
    enc = "conditioner.point_encoder.model.shape_model.encoder."
    per_point = params(enc + "input_proj", enc + "cross_attn.attn.c_kv")
    per_latent = sum(p.numel() for p in model.conditioner.parameters() if p.requires_grad)
    per_latent -= per_point
    encoder = 6 * (per_point * cfg.num_points + per_latent * (cfg.enc_latents + 1)) / seq
    return 6 * params("decoder.", "to_logits.") + attn + encoder


def saved_bytes(model: ReleaseModel, seq: int) -> int:
    """Bytes the autograd graph keeps for backward in one forward of ``model`` (bf16 autocast)."""
    total = [0]

    def pack(t):
        total[0] += t.numel() * t.element_size()
        return t

    idx, tgt, pts = batch(model.config, 1, seq, model.config.num_points, "cpu")
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            model(idx=idx, points=pts, targets=tgt)
    return total[0]


def estimate(seq: int = 9600, probe: int = 480) -> dict:
    """GPU memory of the 500M model: sampling (fp16) and fine-tuning (bf16 autocast, AdamW)."""
    full = ReleaseConfig()
    with torch.device("meta"):
        ref = ReleaseModel(full)
    n_all = ref.num_params()
    n_train = sum(p.numel() for p in ref.parameters() if p.requires_grad)
    # activations: a 1-block model at full width; the block's share and the rest (embeddings,
    # encoder, head, loss) measured at two sequence lengths and extrapolated linearly (flash
    # attention keeps them linear in the sequence)
    torch.manual_seed(0)
    one = ReleaseModel(ReleaseConfig(depth=1, max_seq_len=2 * probe + 2))
    a, b = saved_bytes(one, probe), saved_bytes(one, 2 * probe)
    blk_tok = (b - a) / probe  # bytes per token of one block and the head
    fixed = a - blk_tok * probe  # the encoder's, whatever the sequence
    # without checkpointing each block keeps its own; with it, each keeps its input (fp32) and
    # one block at a time is recomputed in backward
    head_tok = 5121 * (2 + 4 + 4)  # bf16 logits, their fp32 copy, fp32 log-softmax
    block_tok = blk_tok - head_tok
    act_plain = (full.depth * block_tok + head_tok) * seq + fixed
    act_ckpt = (full.depth * full.dim * 4 + block_tok + head_tok) * seq + fixed
    weights = 4 * n_all + 2 * n_train  # fp32 master weights; autocast's bf16 copies
    opt = 4 * n_train + 8 * n_train  # fp32 gradients; AdamW's two moments
    kv = 2 * full.depth * full.heads * full.dim_head * 2  # fp16 K and V, per position
    cross = kv * (full.enc_latents + 1 + full.mem_kv)
    return {
        "params": n_all,
        "trainable": n_train,
        "sample_fp16_GiB_batch1": round((2 * n_all + kv * (full.max_seq_len + 1) + cross) / GiB, 2),
        "sample_fp16_GiB_batch8": round(
            (2 * n_all + 8 * (kv * (full.max_seq_len + 1) + cross)) / GiB, 2
        ),
        "kv_cache_GiB_per_sample": round(kv * (full.max_seq_len + 1) / GiB, 2),
        "finetune_state_GiB": round((weights + opt) / GiB, 2),
        "finetune_activations_GiB_per_seq": round(act_plain / GiB, 2),
        "finetune_activations_GiB_per_seq_ckpt": round(act_ckpt / GiB, 2),
        "finetune_total_GiB_batch1_ckpt": round((weights + opt + act_ckpt) / GiB, 2),
        "finetune_total_GiB_batch1": round((weights + opt + act_plain) / GiB, 2),
        "seq": seq,
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--size", choices=list(SIZES), help="one size in this process")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--seq", type=int, default=512)
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--decode-tokens", type=int, default=128)
    ap.add_argument("--grad-checkpoint", action="store_true")
    ap.add_argument("--estimate", action="store_true", help="the 500M model's GPU memory")
    args = ap.parse_args()
    if args.device == "cpu":
        torch.set_num_threads(1)  # on a shared 2-core host two threads contend (3-5x slower)
    if args.estimate:
        print(json.dumps(estimate(), indent=2))
    elif args.size:
        print(json.dumps(run_one(args)))
    else:
        for size, seq in (("small", 159), ("mid", 1024)):
            cmd = [sys.executable, __file__, "--size", size, "--seq", str(seq)]
            cmd += ["--points", str(args.points), "--steps", str(args.steps)]
            res = subprocess.run(cmd, check=True, capture_output=True, text=True)
            print(res.stdout.strip())


if __name__ == "__main__":
    main()
