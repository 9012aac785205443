"""The training loop: AdamW, warmup and cosine decay, DDP under ``torchrun``, checkpoints.

AdamW (0.9, 0.99), lr 1e-4 with warmup and cosine decay, gradient clipping, steps with a
non-finite gradient skipped, bf16 autocast on GPU, DDP when launched by ``torchrun`` (gloo on
CPU, nccl on GPU); the loss is the mean over every scored token of the global batch.

:func:`train` runs four steps: :func:`~bptdata.train.setup.check_run` (config, data, run folder, device, memory; nothing
written), :func:`_build` (model and optimizer, resumed when asked), :func:`_open_run` (the first
batch read, then the run folder written) and :func:`_steps` (the loop, one :func:`_one_step`
at a time, saved through :meth:`RunState.save`).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict

import torch
import torch.distributed as dist

from .. import __version__
from ..dataset import DatasetError, manifest_sha256
from ..dataset.write import write_bytes_atomic
from ..errors import named
from .checkpoint import build_model, checkpoint_steps, read_checkpoint, rng_state
from .data import TokenStream
from .guard import StepAbandoned, StopSignals, trim_log
from .model import IGNORE
from .setup import RunState, all_sum, check_run, lr_at, make_loader, worker_error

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


def _changed_train_settings(saved: dict, given: dict) -> list[str]:
    """Names of the train settings that differ between a checkpoint and the given config."""
    keys = (set(saved) | set(given)) - RESUMABLE_CHANGES
    return sorted(k for k in keys if saved.get(k) != given.get(k))


def _build(run: RunState, init_weights, resume: bool) -> None:
    """The model (from ``--init`` weights) and AdamW; a resume loads its checkpoint into both."""
    if run.dev.type == "cuda":
        torch.cuda.set_device(run.dev)
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    torch.manual_seed(run.tcfg.seed + run.rank)
    model = build_model(run.mcfg)
    if init_weights is not None:
        model.load_state_dict(init_weights)
    run.model = model.to(run.dev)
    # frozen parameters (the release encoder's unused parts) get no optimizer state
    params = [p for p in model.parameters() if p.requires_grad]
    run.opt = torch.optim.AdamW(
        [
            {"params": [p for p in params if p.dim() >= 2], "weight_decay": run.tcfg.weight_decay},
            {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0},
        ],
        lr=run.tcfg.lr,
        betas=(run.tcfg.beta1, run.tcfg.beta2),
        fused=run.dev.type == "cuda",
    )
    if resume and checkpoint_steps(run.out):
        _resume(run)
    elif resume:
        run.say(f"{run.out}: no checkpoint to resume; starting at step 0")
    run.saved = run.step


def _resume(run: RunState) -> None:
    """Load the latest checkpoint of the run folder into the model and optimizer."""
    ck = read_checkpoint(run.out, device=run.dev, rank=run.rank)
    meta = ck.meta
    if meta["data"]["manifest_sha256"] != manifest_sha256(run.data_dir):
        raise DatasetError(
            f"{run.data_dir}: not the dataset {run.out} was trained on (manifest sha256 "
            "differs); use a new --out"
        )
    if meta["model"] != run.mcfg.to_dict():
        # a fine-tune's sizes come from its --init file: a resume without it has other ones
        init = meta.get("init")
        again = f" (it started from --init {init}: pass it again)" if init else ""
        raise ValueError(f"{run.out}: checkpoint model config differs from the given config{again}")
    changed = _changed_train_settings(meta.get("train", {}), asdict(run.tcfg))
    if changed:
        raise ValueError(
            f"{run.out}: the run was trained with other settings ({', '.join(changed)}); resume "
            "with the same config (only max_steps, the log/val/ckpt intervals, num_workers and "
            "compile may change) or use a new --out"
        )
    run.model.load_state_dict(ck.weights)
    run.opt.load_state_dict(ck.state["optimizer"])
    if ck.rng is not None:
        torch.set_rng_state(ck.rng["torch"])
        if "cuda" in ck.rng and run.dev.type == "cuda":
            torch.cuda.set_rng_state(ck.rng["cuda"])
    saved = (meta.get("world_size"), meta.get("num_workers"))
    if saved != (run.world, run.workers):
        run.say(
            f"note: resuming with {run.world} rank(s) x {run.workers} worker(s), not as saved "
            f"({saved[0]} x {saved[1]}): the data order differs"
        )
    run.say(f"resumed {run.out} at step {ck.step}")
    run.step, run.skipped = ck.step, int(ck.state["skipped"])


def _open_run(run: RunState):
    """Start the train stream and read its first batch, then write the run folder (config,
    log): a run that fails on its data leaves no folder behind. Returns (batches, first)."""
    ds = run.stream("train", skip=run.step)
    batches = iter(make_loader(ds, run.workers, run.dev, run.tcfg.seed))
    try:
        first = next(batches)
    except Exception as exc:
        raise worker_error(exc) from None
    if run.rank == 0:
        try:
            run.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise named(exc, run.out) from exc
        trim_log(run.out / "log.jsonl", run.step)  # the steps after the checkpoint run again
        cfg = {"model": run.mcfg.to_dict(), "train": asdict(run.tcfg)}
        write_bytes_atomic((json.dumps(cfg, indent=2) + "\n").encode(), run.out / "config.json")
    run.meta = {
        "model": run.mcfg.to_dict(),
        "train": asdict(run.tcfg),
        "max_len": run.mcfg.block_size,
        "max_tokens": run.mcfg.block_size - 2,
        "data": {
            "path": str(run.data_dir.resolve()),
            "manifest_sha256": manifest_sha256(run.data_dir),
            "kept": run.manifest.get("counts", {}).get("kept"),
            "rows": run.counts,
        },
        "init": run.init,
        "world_size": run.world,
        "num_workers": run.workers,
        "bptdata_version": __version__,
    }
    return batches, first


@torch.no_grad()
def _validate(run: RunState) -> float | None:
    """Mean validation loss per scored token over ``val_batches`` batches of every rank."""
    model = run.model
    model.eval()
    total = torch.zeros(2, dtype=torch.float64, device=run.dev)
    val = TokenStream(run.data_dir, run.mcfg, run.tcfg, "val", run.rank, run.world)
    for i, b in enumerate(make_loader(val, 0, run.dev, run.tcfg.seed)):
        if i >= run.tcfg.val_batches:
            break
        with run.autocast:
            _, loss = model(
                idx=b["idx"].to(run.dev),
                points=b["points"].to(run.dev),
                targets=b["targets"].to(run.dev),
                reduction="sum",
            )
        total[0] += loss.double()
        total[1] += (b["targets"] != IGNORE).sum()
    model.train()
    all_sum(total, run.world)
    return float(total[0] / total[1]) if total[1] > 0 else None


def _one_step(run: RunState, model, b: dict, lr: float, signals: StopSignals):
    """Forward and backward of batch ``b`` (a stop signal abandons them), then the optimizer
    step, which nothing interrupts. Returns (loss per token, tokens)."""
    dev, world = run.dev, run.world
    with signals.abandonable():
        idx = b["idx"].to(dev, non_blocking=True)
        targets = b["targets"].to(dev, non_blocking=True)
        points = b["points"].to(dev, non_blocking=True)
        ntok = all_sum((targets != IGNORE).sum().double(), world)
        with run.autocast:
            _, loss_sum = model(idx=idx, points=points, targets=targets, reduction="sum")
        # DDP averages gradients over ranks: scale so the result is the global token mean
        (loss_sum * (world / ntok)).backward()
    for g in run.opt.param_groups:
        g["lr"] = lr
    norm = torch.nn.utils.clip_grad_norm_(run.model.parameters(), run.tcfg.grad_clip)
    if torch.isfinite(norm):
        run.opt.step()
    else:
        run.skipped += 1
        run.say(f"step {run.step + 1}: non-finite gradient norm, step skipped")
    run.opt.zero_grad(set_to_none=True)
    run.step += 1
    return float(all_sum(loss_sum.detach().double(), world) / ntok), int(ntok)


def _steps(run: RunState, model, batches, first, end: int, log_f) -> list[float]:
    """Steps up to ``end``: log, validate and checkpoint at their intervals; on a stop signal
    the last complete step is saved and :class:`~bptdata.train.guard.TrainInterrupted`
    raised."""
    tcfg, say = run.tcfg, run.say
    losses: list[float] = []
    t0, tok_window, window_start = time.time(), 0, run.step
    signals = StopSignals(run.world)
    with signals:
        rng = rng_state()  # the state the next step starts from: saved if it is abandoned
        while run.step < end and not signals.agreed(run.dev, run.world):
            lr = lr_at(run.step, tcfg)
            try:
                with signals.abandonable():
                    b, first = (first, None) if first is not None else (next(batches), None)
                loss, ntok = _one_step(run, model, b, lr, signals)
            except StepAbandoned:
                run.opt.zero_grad(set_to_none=True)
                break
            except RuntimeError as exc:
                if signals.signum is None:
                    raise worker_error(exc) from None
                break  # a loader worker stopped by the same Ctrl-C
            rng = rng_state()
            losses.append(loss)
            tok_window += ntok
            if log_f:
                log_f.write(json.dumps({"step": run.step, "loss": loss, "lr": lr, "tokens": ntok}))
                log_f.write("\n")
            if run.step % tcfg.log_every == 0 or run.step == end:
                dt = time.time() - t0
                eta = (end - run.step) * dt / max(1, run.step - window_start)
                say(
                    f"step {run.step}/{end} loss {loss:.4f} lr {lr:.2e} "
                    f"{tok_window / max(dt, 1e-9):,.0f} tok/s ETA {eta / 60:.1f} min"
                )
                tok_window, t0, window_start = 0, time.time(), run.step
            if run.step % tcfg.val_every == 0 or run.step == end:
                if run.counts["val"]["used"]:
                    run.val_loss = _validate(run)
                if run.val_loss is not None:
                    say(f"step {run.step} val loss {run.val_loss:.4f}")
            if run.step % tcfg.ckpt_every == 0 or run.step == end:
                run.save()
        if signals.signum is not None:
            if log_f:
                log_f.flush()
            if run.step > run.saved:  # what the run did is kept: --resume goes on from here
                run.save(rng)
            where = f"checkpoint {run.out / f'model_{run.step:06d}.pt'}" if run.step else ""
            say(f"stopped at step {run.step}; {where or 'no step done'}")
            signals.reraise()
    return losses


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
    workers: int | None = None,
    force: bool = False,
) -> dict:
    """Train (or resume training) a model on a training dataset; write checkpoints to ``out_dir``.

    Launch under ``torchrun`` for DDP (one process per GPU; gloo on CPU, nccl on GPU).
    Ctrl-C or SIGTERM stops the run within the step it arrives in, with a checkpoint of the
    last complete step (:class:`~bptdata.train.guard.TrainInterrupted` is raised); a second
    one stops at once.

    Parameters
    ----------
    data_dir : path
        A finished training dataset (``bptdata tokenize``).
    out_dir : path
        Run folder: checkpoints, ``log.jsonl`` (one line per step) and ``config.json``; nothing
        is written there before the data, model and first batch are checked.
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
    workers : int, optional
        Data loader workers per rank (overrides ``[train] num_workers``); fewer are started
        when the data has too few rows for every worker.
    force : bool
        Start even when the memory estimate exceeds the device's memory (else refused).

    Returns
    -------
    dict with ``step`` (the last step), ``losses`` (training loss per step this call ran),
    ``val_loss`` (last validation loss or None) and ``checkpoint`` (the last one written).
    """
    run, init_weights = check_run(
        data_dir,
        out_dir,
        config=config,
        init=init,
        max_steps=max_steps,
        workers=workers,
        resume=resume,
        device=device,
        log=log,
        force=force,
    )
    try:
        _build(run, init_weights, resume)
        del init_weights
        batches, first = _open_run(run)
        model = run.model
        if run.tcfg.compile:
            model = torch.compile(model)
        if run.world > 1:
            ids = [run.dev.index] if run.dev.type == "cuda" else None
            model = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
        end = run.tcfg.max_steps if stop_after is None else min(stop_after, run.tcfg.max_steps)
        run.say(
            f"model {run.model.num_params() / 1e6:.2f}M params, {run.world} rank(s), device "
            f"{run.dev}, {'bf16' if run.bf16 else 'fp32'}, {run.workers} loader worker(s), "
            f"steps {run.step}..{end} of {run.tcfg.max_steps}"
        )
        model.train()
        # line-buffered: a full disk fails the write of that line, not a close after an error
        log_f = open(run.out / "log.jsonl", "a", buffering=1) if run.rank == 0 else None  # noqa: SIM115
        try:
            losses = _steps(run, model, batches, first, end, log_f)
        except OSError as exc:  # a full disk under log.jsonl's writes, which name no file
            raise named(exc, run.out / "log.jsonl") from exc
        finally:
            if log_f:
                log_f.close()
    finally:
        if run.own_group:
            dist.destroy_process_group()
    return {
        "step": run.step,
        "losses": losses,
        "val_loss": run.val_loss,
        "checkpoint": run.checkpoint,
    }
