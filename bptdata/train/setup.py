"""What a training run is before its first step: its checked settings and shared state.

:func:`check_run` reads the config, checks the data, the run folder, the device, the memory
and the loader workers, and writes nothing; :class:`RunState` carries what the steps of
:func:`bptdata.train.loop.train` share.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from ..dataset import DatasetError, load_manifest, verify_dataset
from .checkpoint import read_init, save_checkpoint
from .config import TrainConfig, load_config
from .data import TokenStream, count_rows, describe_counts
from .guard import check_memory, pick_device, refuse_run_folder
from .kinds import expect_training_data


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to ``lr``, then cosine decay to ``lr * min_lr_ratio`` at ``max_steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.max_steps - cfg.warmup_steps)
    t = min(1.0, (step - cfg.warmup_steps) / span)
    lo = cfg.lr * cfg.min_lr_ratio
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * t))


def setup_ddp() -> tuple[int, int, int, bool]:
    """(rank, local rank, world size, whether this call created the process group)."""
    if "RANK" not in os.environ or int(os.environ.get("WORLD_SIZE", "1")) == 1:
        return 0, 0, 1, False
    if dist.is_initialized():
        return dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)), dist.get_world_size(), False
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    return dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)), dist.get_world_size(), True


def all_sum(t: torch.Tensor, world: int) -> torch.Tensor:
    """``t`` summed over the DDP ranks (in place; as it is with one rank)."""
    if world > 1:
        dist.all_reduce(t)
    return t


def make_loader(ds: TokenStream, workers: int, dev: torch.device, seed: int) -> DataLoader:
    """A loader of whole batches (the stream batches by tokens) with its own seed source."""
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


def loader_workers(asked: int, rows: int, world: int) -> int:
    """Loader workers per rank so that every reader (rank x worker) gets rows: ``asked``, or
    as many as ``rows`` allow (0: the rank's own process reads)."""
    fit = rows // max(1, world)
    return min(asked, fit) if fit >= 2 else 0


def worker_error(exc: Exception) -> Exception:
    """A loader worker's failure as one line: torch re-raises it with the worker's traceback
    in the message; keep the last line (the error, which names the shard)."""
    text = str(exc)
    if "Original Traceback" not in text:
        return exc
    last = [line for line in text.splitlines() if line.strip()][-1]
    last = re.sub(r"^[\w.]+(Error|Exception): ", "", last)
    return DatasetError(f"a data loader worker failed: {last}")


@dataclass
class RunState:
    """What the steps of :func:`train` share: the checked settings, then the model."""

    data_dir: Path
    out: Path
    mcfg: object
    tcfg: TrainConfig
    manifest: dict
    init: str | None
    rank: int = 0
    world: int = 1
    own_group: bool = False
    dev: torch.device = field(default_factory=lambda: torch.device("cpu"))
    bf16: bool = False
    say: Callable[[str], None] = print
    counts: dict = field(default_factory=dict)
    workers: int = 0
    model: torch.nn.Module | None = None
    opt: torch.optim.Optimizer | None = None
    step: int = 0
    skipped: int = 0
    saved: int = 0
    val_loss: float | None = None
    checkpoint: Path | None = None
    meta: dict = field(default_factory=dict)

    @property
    def autocast(self):
        if self.bf16:
            return torch.autocast(device_type=self.dev.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def stream(self, split: str, skip: int = 0) -> TokenStream:
        """The train stream (shuffled, augmented, endless) or the val stream (one pass)."""
        return TokenStream(
            self.data_dir, self.mcfg, self.tcfg, split, rank=self.rank, world=self.world, skip=skip
        )

    def save(self, rng: dict | None = None) -> None:
        """Checkpoint the current step (``rng``: the RNG state to store, else the current)."""
        self.checkpoint = save_checkpoint(
            self.out,
            self.step,
            self.model,
            self.opt,
            state={"skipped": self.skipped},
            meta={**self.meta, "val_loss": self.val_loss},
            rank=self.rank,
            world=self.world,
            rng=rng,
        )
        self.saved = self.step


def check_run(
    data_dir, out_dir, *, config, init, max_steps, workers, resume, device, log, force
) -> tuple[RunState, dict | None]:
    """The run :func:`bptdata.train.loop.train` was asked for (its arguments), with config,
    data, run folder, device, memory and loader workers checked; nothing built or written.
    Returns the state and the ``--init`` weights (None without)."""
    mcfg, tcfg = load_config(config)
    init_weights = None
    if init is not None:
        mcfg, init_weights = read_init(init, mcfg)
    if max_steps is not None:
        tcfg.max_steps = max_steps
    if workers is not None:
        if workers < 0:
            raise ValueError(f"--workers must be >= 0, not {workers}")
        tcfg.num_workers = workers
    expect_training_data(data_dir)
    manifest = load_manifest(data_dir)
    if manifest.get("kind") != "train":
        raise DatasetError(
            f"{data_dir}: a {manifest.get('kind', 'unknown')} dataset, not a training dataset; "
            f"tokenize it first: bptdata tokenize {data_dir} --out TRAIN_DIR "
            f"--max-len {mcfg.block_size - 2}"
        )
    verify_dataset(data_dir, manifest)  # a damaged shard named now, not mid-run
    out = Path(out_dir)
    if not resume:
        refuse_run_folder(out)
    run = RunState(Path(data_dir), out, mcfg, tcfg, manifest, None if init is None else str(init))
    run.rank, local_rank, run.world, run.own_group = setup_ddp()
    run.dev = pick_device(device, local_rank)
    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    run.say = say if run.rank == 0 else (lambda s: None)
    run.bf16 = tcfg.precision == "bf16" or (tcfg.precision == "auto" and run.dev.type == "cuda")
    check_memory(mcfg, tcfg, run.dev, run.bf16, run.say, force=force)
    run.counts = count_rows(data_dir, mcfg.block_size, tcfg.val_fraction)
    run.say(describe_counts(run.counts))
    train_c = run.counts["train"]
    if not train_c["used"]:
        raise DatasetError(
            f"{data_dir}: none of its {train_c['rows']} training rows fits the context "
            f"({run.counts['context']} tokens); tokenize with --max-len "
            f"{run.counts['fit_max_len']} or use a config with block_size >= "
            f"{train_c['longest'] + 2}"
        )
    if train_c["used"] < run.world:
        raise DatasetError(
            f"{data_dir}: {train_c['used']} training rows for {run.world} ranks; every rank "
            "needs rows: use fewer ranks or more data"
        )
    if train_c["too_long"] > train_c["used"]:
        run.say(
            f"WARNING: this run skips most training rows ({train_c['too_long']} of "
            f"{train_c['rows']}) as longer than the context"
        )
    run.workers = loader_workers(tcfg.num_workers, train_c["used"], run.world)
    if run.workers < tcfg.num_workers:
        run.say(
            f"note: {run.workers} loader worker(s), not {tcfg.num_workers}: {train_c['used']} "
            f"training rows for {run.world} rank(s) give no more readers rows"
        )
    if tcfg.max_steps <= tcfg.warmup_steps:
        run.say(
            f"WARNING: the run ends at step {tcfg.max_steps}, inside its {tcfg.warmup_steps}-"
            f"step warmup: the learning rate never reaches {tcfg.lr:g} (it ends at "
            f"{lr_at(tcfg.max_steps - 1, tcfg):.2e}); set [train] warmup_steps below max_steps"
        )
    return run, init_weights
