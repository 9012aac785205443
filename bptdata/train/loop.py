"""The training loop: AdamW, warmup and cosine decay, DDP under ``torchrun``, checkpoints.

AdamW (0.9, 0.99), lr 1e-4 with warmup and cosine decay, gradient clipping, steps with a
non-finite gradient skipped, bf16 autocast on GPU, DDP when launched by ``torchrun`` (gloo on
CPU, nccl on GPU); the loss is the mean over every scored token of the global batch.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from .. import __version__
from ..dataset import DatasetError, load_manifest, manifest_sha256, verify_dataset
from ..dataset.write import write_bytes_atomic
from ..errors import named
from .checkpoint import build_model, checkpoint_steps, read_checkpoint, read_init, save_checkpoint
from .config import TrainConfig, load_config
from .data import TokenStream, count_rows, describe_counts
from .guard import StopSignals, check_memory, pick_device, refuse_run_folder, trim_log
from .model import IGNORE, ModelConfig

#: train settings a resume may change: they do not alter what the steps so far computed
RESUMABLE_CHANGES = {
    "max_steps",
    "log_every",
    "val_every",
    "val_batches",
    "ckpt_every",
    "num_workers",
    "compile",
}


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to ``lr``, then cosine decay to ``lr * min_lr_ratio`` at ``max_steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.max_steps - cfg.warmup_steps)
    t = min(1.0, (step - cfg.warmup_steps) / span)
    lo = cfg.lr * cfg.min_lr_ratio
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * t))


def _changed_train_settings(saved: dict, given: dict) -> list[str]:
    """Names of the train settings that differ between a checkpoint and the given config."""
    keys = (set(saved) | set(given)) - RESUMABLE_CHANGES
    return sorted(k for k in keys if saved.get(k) != given.get(k))


def _setup_ddp() -> tuple[int, int, int, bool]:
    """(rank, local rank, world size, whether this call created the process group)."""
    if "RANK" not in os.environ or int(os.environ.get("WORLD_SIZE", "1")) == 1:
        return 0, 0, 1, False
    if dist.is_initialized():
        return dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)), dist.get_world_size(), False
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    return dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)), dist.get_world_size(), True


def _all_sum(t: torch.Tensor, world: int) -> torch.Tensor:
    if world > 1:
        dist.all_reduce(t)
    return t


def _stream(data_dir, mcfg: ModelConfig, tcfg: TrainConfig, split: str, rank: int, world: int,
            skip: int = 0) -> TokenStream:  # fmt: skip
    """The train stream (shuffled, augmented, endless) or the val stream (one ordered pass)."""
    train_split = split == "train"
    return TokenStream(
        data_dir,
        split=split,
        val_fraction=tcfg.val_fraction,
        max_len=mcfg.block_size,
        num_points=mcfg.num_points,
        batch_tokens=tcfg.batch_tokens,
        max_batch=tcfg.max_batch,
        shuffle=tcfg.shuffle and train_split,
        shuffle_buffer=tcfg.shuffle_buffer,
        augment=tcfg.augment and train_split,
        scale_range=(tcfg.scale_low, tcfg.scale_high),
        seed=tcfg.seed,
        rank=rank,
        world=world,
        skip=skip,
        repeat=train_split,
    )


def _loader(ds: TokenStream, workers: int, dev: torch.device, seed: int) -> DataLoader:
    return DataLoader(
        ds,
        batch_size=None,
        num_workers=workers,
        pin_memory=dev.type == "cuda",
        prefetch_factor=4 if workers else None,
        # its own seed source: creating a loader must not draw from the global RNG that
        # dropout uses (a resumed run creates it at another point of that stream)
        generator=torch.Generator().manual_seed(seed),
    )


@torch.no_grad()
def _validate(model, data_dir, mcfg, tcfg, dev, autocast, rank: int, world: int) -> float | None:
    """Mean validation loss per scored token over ``val_batches`` batches of every rank."""
    model.eval()
    total = torch.zeros(2, dtype=torch.float64, device=dev)
    val = _stream(data_dir, mcfg, tcfg, "val", rank, world)
    for i, b in enumerate(_loader(val, 0, dev, tcfg.seed)):
        if i >= tcfg.val_batches:
            break
        with autocast:
            _, loss = model(
                idx=b["idx"].to(dev),
                points=b["points"].to(dev),
                targets=b["targets"].to(dev),
                reduction="sum",
            )
        total[0] += loss.double()
        total[1] += (b["targets"] != IGNORE).sum()
    model.train()
    _all_sum(total, world)
    return float(total[0] / total[1]) if total[1] > 0 else None


def _resume(out: Path, data_dir, data_sha: str, mcfg, tcfg, model, opt, dev, rank, world, say):
    """Load the latest checkpoint of ``out`` into ``model`` and ``opt``; (step, skipped)."""
    ck = read_checkpoint(out, device=dev, rank=rank)
    meta = ck.meta
    if meta["data"]["manifest_sha256"] != data_sha:
        raise DatasetError(
            f"{data_dir}: not the dataset {out} was trained on (manifest sha256 differs); "
            "use a new --out"
        )
    if meta["model"] != mcfg.to_dict():
        # a fine-tune's sizes come from its --init file: a resume without it has other ones
        init = meta.get("init")
        again = f" (it started from --init {init}: pass it again)" if init else ""
        raise ValueError(f"{out}: checkpoint model config differs from the given config{again}")
    changed = _changed_train_settings(meta.get("train", {}), asdict(tcfg))
    if changed:
        raise ValueError(
            f"{out}: the run was trained with other settings ({', '.join(changed)}); resume "
            "with the same config (only max_steps, the log/val/ckpt intervals, num_workers and "
            "compile may change) or use a new --out"
        )
    model.load_state_dict(ck.weights)
    opt.load_state_dict(ck.state["optimizer"])
    if ck.rng is not None:
        torch.set_rng_state(ck.rng["torch"])
        if "cuda" in ck.rng and dev.type == "cuda":
            torch.cuda.set_rng_state(ck.rng["cuda"])
    if (meta.get("world_size"), meta.get("num_workers")) != (world, tcfg.num_workers):
        say(
            f"note: resuming with {world} rank(s) x {tcfg.num_workers} worker(s), not as "
            f"saved ({meta.get('world_size')} x {meta.get('num_workers')}): the data order differs"
        )
    say(f"resumed {out} at step {ck.step}")
    return ck.step, int(ck.state["skipped"])


def train(
    data_dir,
    out_dir,
    config: str | os.PathLike | dict | None = None,
    max_steps: int | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    device: str | None = None,
    log: Callable[[str], None] | None = None,
    init: str | os.PathLike | None = None,
) -> dict:
    """Train (or resume training) a model on a training dataset; write checkpoints to ``out_dir``.

    Launch under ``torchrun`` for DDP (one process per GPU; gloo on CPU, nccl on GPU).

    Parameters
    ----------
    data_dir : path
        A finished training dataset (``bptdata tokenize``).
    out_dir : path
        Run folder: checkpoints, ``log.jsonl`` (one line per step) and ``config.json``.
    config : path, name or dict
        TOML config (see :func:`~bptdata.train.config.load_config`); ``tiny`` when None.
    max_steps : int, optional
        Overrides the config's ``max_steps`` (the length of the schedule).
    resume : bool
        Continue from the latest checkpoint in ``out_dir``: weights, optimizer, step, RNG state
        and the data stream's position.
    stop_after : int, optional
        Stop (with a checkpoint) after this many steps, as an interrupted run would; the
        schedule still runs to ``max_steps``.
    device : str, optional
        ``cuda:<local rank>`` when a GPU is present, else ``cpu``.
    log : callable, optional
        Where progress lines go (rank 0 only); stderr by default.
    init : path, optional
        Start from these weights (fine-tuning): a bptdata run, or a release file such as
        ``bpt-8-16-500m.pt`` with the ``release`` config (its sizes read off the file).

    Returns
    -------
    dict with ``step`` (the last step), ``losses`` (training loss per step this call ran),
    ``val_loss`` (last validation loss or None) and ``checkpoint`` (the last one written).
    """
    mcfg, tcfg = load_config(config)
    init_weights = None
    if init is not None:
        mcfg, init_weights = read_init(init, mcfg)
    if max_steps is not None:
        tcfg.max_steps = max_steps
    out = Path(out_dir)
    # everything checked before a model is built or a file written
    manifest = load_manifest(data_dir)
    if manifest.get("kind") != "train":
        raise DatasetError(
            f"{data_dir}: a {manifest.get('kind', 'unknown')} dataset, not a training dataset; "
            f"tokenize it first: bptdata tokenize {data_dir} --out TRAIN_DIR "
            f"--max-len {mcfg.block_size - 2}"
        )
    verify_dataset(data_dir, manifest)  # a damaged shard named now, not mid-run
    if not resume:
        refuse_run_folder(out)
    rank, local_rank, world, own_group = _setup_ddp()
    dev = pick_device(device, local_rank)
    is_main = rank == 0
    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    if not is_main:
        say = lambda s: None  # noqa: E731
    bf16 = tcfg.precision == "bf16" or (tcfg.precision == "auto" and dev.type == "cuda")
    check_memory(mcfg, tcfg, dev, bf16, say)
    counts = count_rows(data_dir, mcfg.block_size, tcfg.val_fraction)
    say(describe_counts(counts))
    train_c = counts["train"]
    if not train_c["used"]:
        raise DatasetError(
            f"{data_dir}: none of its {train_c['rows']} training rows fits the context "
            f"({counts['context']} tokens); tokenize with --max-len {counts['fit_max_len']} "
            f"or use a config with block_size >= {train_c['longest'] + 2}"
        )
    if train_c["too_long"] > train_c["used"]:
        say(
            f"WARNING: this run skips most training rows ({train_c['too_long']} of "
            f"{train_c['rows']}) as longer than the context"
        )
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    autocast = (
        torch.autocast(device_type=dev.type, dtype=torch.bfloat16)
        if bf16
        else contextlib.nullcontext()
    )
    data_sha = manifest_sha256(data_dir)

    torch.manual_seed(tcfg.seed + rank)
    model = build_model(mcfg)
    if init_weights is not None:
        model.load_state_dict(init_weights)
        del init_weights
    model = model.to(dev)
    # frozen parameters (the release encoder's unused parts) get no optimizer state
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]
    opt = torch.optim.AdamW(
        [
            {"params": decay, "weight_decay": tcfg.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ],
        lr=tcfg.lr,
        betas=(tcfg.beta1, tcfg.beta2),
        fused=dev.type == "cuda",
    )
    step, skipped_total = 0, 0
    if resume and checkpoint_steps(out):
        step, skipped_total = _resume(
            out, data_dir, data_sha, mcfg, tcfg, model, opt, dev, rank, world, say
        )
    elif resume:
        say(f"{out}: no checkpoint to resume; starting at step 0")
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        trim_log(out / "log.jsonl", step)  # the steps after the checkpoint run again
        cfg_text = json.dumps({"model": mcfg.to_dict(), "train": asdict(tcfg)}, indent=2) + "\n"
        write_bytes_atomic(cfg_text.encode(), out / "config.json")

    raw_model = model
    if tcfg.compile:
        model = torch.compile(model)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None
        )
    has_val = counts["val"]["used"] > 0
    meta = {
        "model": mcfg.to_dict(),
        "train": asdict(tcfg),
        "max_len": mcfg.block_size,
        "max_tokens": mcfg.block_size - 2,
        "data": {
            "path": str(Path(data_dir).resolve()),
            "manifest_sha256": data_sha,
            "kept": manifest.get("counts", {}).get("kept"),
            "rows": counts,
        },
        "init": None if init is None else str(init),
        "world_size": world,
        "num_workers": tcfg.num_workers,
        "bptdata_version": __version__,
    }

    end = tcfg.max_steps if stop_after is None else min(stop_after, tcfg.max_steps)
    say(
        f"model {raw_model.num_params() / 1e6:.2f}M params, {world} rank(s), device {dev}, "
        f"{'bf16' if bf16 else 'fp32'}, steps {step}..{end} of {tcfg.max_steps}"
    )
    losses: list[float] = []
    val_loss, ckpt = None, None
    # line-buffered: a full disk fails the write of that line, not a close after an error
    log_f = open(out / "log.jsonl", "a", buffering=1) if is_main else None  # noqa: SIM115
    train_stream = _stream(data_dir, mcfg, tcfg, "train", rank, world, skip=step)
    batches = iter(_loader(train_stream, tcfg.num_workers, dev, tcfg.seed))
    t0, tok_window, start_step = time.time(), 0, step
    saved = step
    model.train()
    signals = StopSignals()
    try:
        with signals:
            while step < end:
                if signals.agreed(dev, world):
                    break
                lr = lr_at(step, tcfg)
                for g in opt.param_groups:
                    g["lr"] = lr
                try:
                    b = next(batches)
                except RuntimeError:
                    if signals.signum is None:
                        raise
                    break  # a loader worker stopped by the same Ctrl-C
                idx, targets = (
                    b["idx"].to(dev, non_blocking=True),
                    b["targets"].to(dev, non_blocking=True),
                )
                points = b["points"].to(dev, non_blocking=True)
                ntok = _all_sum((targets != IGNORE).sum().double(), world)
                with autocast:
                    _, loss_sum = model(idx=idx, points=points, targets=targets, reduction="sum")
                # DDP averages gradients over ranks: scale so the result is the global token mean
                (loss_sum * (world / ntok)).backward()
                norm = torch.nn.utils.clip_grad_norm_(raw_model.parameters(), tcfg.grad_clip)
                if torch.isfinite(norm):
                    opt.step()
                else:
                    skipped_total += 1
                    say(f"step {step + 1}: non-finite gradient norm, step skipped")
                opt.zero_grad(set_to_none=True)
                step += 1
                loss = float(_all_sum(loss_sum.detach().double(), world) / ntok)
                losses.append(loss)
                tok_window += int(ntok)
                if log_f:
                    log_f.write(
                        json.dumps({"step": step, "loss": loss, "lr": lr, "tokens": int(ntok)})
                        + "\n"
                    )
                if step % tcfg.log_every == 0 or step == end:
                    dt = time.time() - t0
                    rate = tok_window / max(dt, 1e-9)
                    eta = (end - step) * dt / max(1, step - start_step)
                    say(
                        f"step {step}/{end} loss {loss:.4f} lr {lr:.2e} {rate:,.0f} tok/s "
                        f"ETA {eta / 60:.1f} min"
                    )
                    if log_f:
                        log_f.flush()
                    tok_window, t0, start_step = 0, time.time(), step
                if step % tcfg.val_every == 0 or step == end:
                    if has_val:
                        val_loss = _validate(
                            raw_model, data_dir, mcfg, tcfg, dev, autocast, rank, world
                        )
                    if val_loss is not None:
                        say(f"step {step} val loss {val_loss:.4f}")
                if step % tcfg.ckpt_every == 0 or step == end:
                    state = {"skipped": skipped_total}
                    ckpt = save_checkpoint(
                        out, step, raw_model, opt, state, {**meta, "val_loss": val_loss}, rank,
                        world,
                    )  # fmt: skip
                    saved = step
            if signals.signum is not None:
                if log_f:
                    log_f.flush()
                if step > saved:  # what the run did is kept: --resume goes on from here
                    state = {"skipped": skipped_total}
                    ckpt = save_checkpoint(
                        out, step, raw_model, opt, state, {**meta, "val_loss": val_loss}, rank,
                        world,
                    )  # fmt: skip
                where = f"checkpoint {out / f'model_{step:06d}.pt'}" if step else "no step done"
                say(f"stopped at step {step}; {where}")
                signals.reraise()
    except OSError as exc:  # a full disk under log.jsonl's writes, which name no file
        raise named(exc, out / "log.jsonl") from exc
    finally:
        if log_f:
            log_f.close()
        if own_group:
            dist.destroy_process_group()
    return {"step": step, "losses": losses, "val_loss": val_loss, "checkpoint": ckpt}
