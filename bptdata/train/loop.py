"""Train the point-cloud-conditioned BPT model on a training dataset (``bptdata tokenize``).

One readable file in the manner of nanoGPT: the config, the data stream, the loop, checkpoints.

- Data: :class:`TokenStream` is an ``IterableDataset`` over the dataset's shards. Work units
  (row groups, or single rows when there are fewer row groups than readers) go to DDP ranks and
  loader workers round-robin, so no two readers see the same row. It shuffles units per epoch
  and rows through a buffer, draws ``num_points`` of the stored points per sample, optionally
  augments (per-axis scale, re-quantize, re-tokenize) and batches by a token budget. Every
  random choice about a sample is seeded by (seed, epoch, uid), so a resumed run sees the same
  batches as an uninterrupted one.
- Validation rows are held out by a hash of the uid (:func:`is_val`).
- Loop: AdamW (0.9, 0.99), lr 1e-4 with warmup and cosine decay, gradient clipping, steps with
  a non-finite gradient skipped, bf16 autocast on GPU, DDP when launched by ``torchrun``
  (gloo on CPU, nccl on GPU); the loss is the mean over every scored token of the global batch.
- Checkpoints: ``model_<step>.pt`` (weights), ``meta_<step>.json`` (model config, vocabulary,
  max length, the data manifest's sha256), ``state_<step>.pt`` (optimizer) and
  ``rng_<step>_<rank>.pt``; all load with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from .. import __version__
from ..codec import encode
from ..constants import BLOCK_SIZE, OFFSET_SIZE, VOCAB_SIZE
from ..dataset import DatasetError, load_manifest, manifest_sha256, shard_paths
from ..points import uid_seed
from ..quantize import dequantize, preprocess
from ..schema import column_to_arrays
from .model import BOS, EOS, IGNORE, NUM_IDS, PAD, MeshTransformer, ModelConfig

#: the bundled training configs (tiny, paper), inside the installed package
CONFIG_DIR = Path(str(resources.files("bptdata.train") / "configs"))


@dataclass
class TrainConfig:
    """Optimization and data settings; the TOML configs' ``[train]`` table sets these fields."""

    max_steps: int = 2000  # optimizer steps; the cosine schedule ends here
    batch_tokens: int = 4096  # token budget per rank and step (padded positions counted)
    max_batch: int = 32  # at most this many sequences per rank and step
    lr: float = 1e-4  # paper, section 5
    beta1: float = 0.9
    beta2: float = 0.99
    weight_decay: float = 0.1  # on matrices and embeddings only
    min_lr_ratio: float = 0.1  # the cosine decays to lr * this
    warmup_steps: int = 100
    grad_clip: float = 1.0
    augment: bool = False  # per-axis scale, re-quantize, re-tokenize
    scale_low: float = 0.95  # the release's augmentation range
    scale_high: float = 1.05
    shuffle: bool = True  # units per epoch and rows through a buffer
    shuffle_buffer: int = 256
    num_workers: int = 2  # data loader workers per rank
    val_fraction: float = 0.01  # share of uids held out (by hash)
    val_every: int = 500
    val_batches: int = 20  # per rank
    ckpt_every: int = 1000
    log_every: int = 10
    seed: int = 0
    compile: bool = False  # torch.compile the model (GPU)
    precision: str = "auto"  # auto (bf16 on GPU, fp32 on CPU), bf16 or fp32

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown train config keys: {sorted(unknown)}")
        return cls(**d)


def load_config(config: str | os.PathLike | dict | None = None) -> tuple[ModelConfig, TrainConfig]:
    """Model and train configs from a TOML file, a bundled name (``tiny``, ``paper``) or a dict.

    The TOML (or dict) has a ``[model]`` table of :class:`~bptdata.model.ModelConfig` fields and
    a ``[train]`` table of :class:`TrainConfig` fields; missing fields keep their defaults.
    """
    if config is None:
        config = "tiny"
    if isinstance(config, dict):
        d = config
    else:
        path = Path(config)
        if not path.exists() and (CONFIG_DIR / f"{config}.toml").exists():
            path = CONFIG_DIR / f"{config}.toml"
        if not path.exists():
            names = sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))
            raise FileNotFoundError(f"{config}: no such config file or bundled config {names}")
        with open(path, "rb") as fh:
            d = tomllib.load(fh)
    unknown = set(d) - {"model", "train"}
    if unknown:
        raise ValueError(f"config: unknown tables {sorted(unknown)} (want [model] and [train])")
    return ModelConfig.from_dict(d.get("model", {})), TrainConfig.from_dict(d.get("train", {}))


def is_val(uid: str, fraction: float) -> bool:
    """Whether ``uid`` is in the validation split (a stable hash of the uid below ``fraction``)."""
    return fraction > 0 and uid_seed(uid, salt=0x7A1) / 2.0**64 < fraction


# ---------------------------------------------------------------------------- data


def augment_scale(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    scale: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scale a quantized mesh per axis, re-quantize, re-tokenize; move its points along.

    Parameters
    ----------
    vertices : (V, 3) int16, faces : (F, 3) int32
        The stored quantized mesh.
    points, normals : (N, 3) float
        Its stored surface points and normals in ``[-1, 1]``.
    scale : (3,) float
        Per-axis factors (0.95-1.05 in the release).

    Returns
    -------
    tokens : (T,) int32
        BPT tokens of the scaled mesh after the reference preprocessing.
    points, normals : (N, 3) float32
        The same surface points in the scaled mesh's normalized frame (normals re-normalized).
    """
    v = dequantize(vertices).astype(np.float64) * scale  # (V, 3)
    q = preprocess(v, faces)
    # preprocess centres the bounding box and scales its largest extent to 2 * 0.95
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre, s = (lo + hi) / 2.0, 2.0 * 0.95 / ((hi - lo).max() + 1e-6)
    p = ((points * scale - centre) * s).astype(np.float32)
    n = normals / scale  # normals transform by the inverse transpose
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return encode(q.vertices, q.faces), p, n.astype(np.float32)


def _read_rows(shard: Path, group: int, start: int, stop: int, columns: list[str]) -> list[dict]:
    """Rows ``[start, stop)`` of one row group as dicts of numpy arrays."""
    table = pq.ParquetFile(shard).read_row_group(group, columns=columns).slice(start, stop - start)
    cols = {}
    for name in columns:
        col = table.column(name).combine_chunks()
        if name == "tokens":
            off = col.offsets.to_numpy()
            flat = col.values.to_numpy(zero_copy_only=False).astype(np.int64)
            cols[name] = [flat[off[i] : off[i + 1]] for i in range(len(col))]
        elif name in ("vertices", "faces", "points", "normals"):
            dtype = {"vertices": np.int16, "faces": np.int32}.get(name, np.float32)
            cols[name] = column_to_arrays(col, dtype)
        else:
            cols[name] = col.to_pylist()
    return [{k: v[i] for k, v in cols.items()} for i in range(table.num_rows)]


class TokenStream(IterableDataset):
    """Batches of (BOS + tokens, tokens + EOS, points) from a training dataset.

    Parameters
    ----------
    data_dir : path
        A finished training dataset (``bptdata tokenize``).
    split : {"train", "val"}
        Rows whose uid hashes below ``val_fraction`` are "val", the rest "train".
    max_len : int
        Longest sequence incl. BOS and EOS (the model's block_size); longer rows are skipped.
    num_points : int
        Points drawn (without replacement) from each row's stored points.
    batch_tokens, max_batch : int
        A batch closes before its padded size (rows x longest) would pass ``batch_tokens`` or
        its rows ``max_batch``.
    rank, world : int
        This DDP rank and the number of ranks.
    skip : int
        Batches of this rank's stream to skip (a resumed run skips those it trained on).
    repeat : bool
        Loop over epochs forever (training) or stop after one pass (validation).

    Yields
    ------
    dict with ``idx`` (B, T) int64 (BOS first, PAD after the end), ``targets`` (B, T) int64
    (EOS last, IGNORE after), ``points`` (B, num_points, 6) float32 (xyz, normal) and
    ``uids`` (list of B str).
    """

    def __init__(
        self,
        data_dir,
        split: str = "train",
        val_fraction: float = 0.0,
        max_len: int = 10000,
        num_points: int = 4096,
        batch_tokens: int = 4096,
        max_batch: int = 32,
        shuffle: bool = True,
        shuffle_buffer: int = 256,
        augment: bool = False,
        scale_range: tuple[float, float] = (0.95, 1.05),
        seed: int = 0,
        rank: int = 0,
        world: int = 1,
        skip: int = 0,
        repeat: bool = True,
    ):
        super().__init__()
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        self.data_dir = Path(data_dir)
        self.shards = shard_paths(data_dir)
        self.groups = []  # (shard index, row group, rows)
        for si, shard in enumerate(self.shards):
            md = pq.ParquetFile(shard).metadata
            for g in range(md.num_row_groups):
                self.groups.append((si, g, md.row_group(g).num_rows))
        self.split, self.val_fraction = split, val_fraction
        self.max_len, self.num_points = max_len, num_points
        self.batch_tokens, self.max_batch = batch_tokens, max_batch
        self.shuffle, self.shuffle_buffer = shuffle, shuffle_buffer
        self.augment, self.scale_range = augment, scale_range
        self.seed, self.rank, self.world, self.skip, self.repeat = seed, rank, world, skip, repeat
        self.columns = ["uid", "tokens", "points", "normals"]
        if augment:
            self.columns += ["vertices", "faces"]

    def units(self, readers: int) -> list[tuple[int, int, int, int]]:
        """Work units (shard, row group, start, stop): row groups, or rows if too few groups."""
        if len(self.groups) >= readers:
            return [(si, g, 0, n) for si, g, n in self.groups]
        return [(si, g, r, r + 1) for si, g, n in self.groups for r in range(n)]

    def _samples(self, reader: int, readers: int) -> Iterator[tuple[int, dict]]:
        """(epoch, row) of this reader's rows of the split, forever (or one epoch)."""
        units = self.units(readers)
        epoch = 0
        while True:
            order = list(range(len(units)))
            if self.shuffle:
                np.random.default_rng([self.seed, epoch, 0x5EED]).shuffle(order)
            found = 0
            for k in order[reader::readers]:
                si, g, start, stop = units[k]
                for row in _read_rows(self.shards[si], g, start, stop, self.columns):
                    if is_val(row["uid"], self.val_fraction) != (self.split == "val"):
                        continue
                    if len(row["tokens"]) + 2 > self.max_len:
                        continue  # does not fit the context (with BOS and EOS)
                    found += 1
                    yield epoch, row
            if not self.repeat:
                return
            if not found:
                raise DatasetError(
                    f"{self.data_dir}: reader {reader} of {readers} got no {self.split} rows "
                    f"that fit the context ({self.max_len - 2} tokens); use fewer ranks or "
                    "loader workers, more data, or tokenize with a matching --max-len"
                )
            epoch += 1

    def _prepare(self, epoch: int, row: dict) -> dict:
        """Sequence and points of one row, augmented when asked (seeded by seed, epoch, uid)."""
        rng = np.random.default_rng([self.seed, epoch, uid_seed(row["uid"])])
        tokens, points, normals = row["tokens"], row["points"], row["normals"]
        if self.augment:
            scale = rng.uniform(self.scale_range[0], self.scale_range[1], size=3)
            t, p, n = augment_scale(row["vertices"], row["faces"], points, normals, scale)
            if len(t) + 2 <= self.max_len:  # else keep the stored stream
                tokens, points, normals = t, p, n
        n = len(points)
        pick = rng.choice(n, self.num_points, replace=n < self.num_points)
        pts = np.concatenate([points[pick], normals[pick]], axis=1).astype(np.float32)
        seq = np.concatenate([[BOS], np.asarray(tokens, dtype=np.int64), [EOS]])
        return {"uid": row["uid"], "seq": seq, "points": pts}

    def _shuffled(
        self, samples: Iterator[tuple[int, dict]], reader: int
    ) -> Iterator[tuple[int, dict]]:
        """(epoch, row) through a shuffle buffer."""
        rng = np.random.default_rng([self.seed, reader, 0xB0F])
        buf: list[tuple[int, dict]] = []
        for item in samples:
            if not self.shuffle or self.shuffle_buffer <= 1:
                yield item
                continue
            buf.append(item)
            if len(buf) >= self.shuffle_buffer:
                i = int(rng.integers(len(buf)))
                buf[i], buf[-1] = buf[-1], buf[i]
                yield buf.pop()
        rng.shuffle(buf)
        yield from buf

    def _batches(self, samples: Iterator[tuple[int, dict]]) -> Iterator[list[tuple[int, dict]]]:
        """Group rows by the token budget of their stored streams (augmentation moves a
        stream's length by a few percent; the budget is not re-checked after it)."""
        batch: list[tuple[int, dict]] = []
        longest = 0
        for item in samples:
            n = len(item[1]["tokens"]) + 1
            if batch and (
                (len(batch) + 1) * max(longest, n) > self.batch_tokens
                or len(batch) >= self.max_batch
            ):
                yield batch
                batch, longest = [], 0
            batch.append(item)
            longest = max(longest, n)
        if batch:
            yield batch

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        reader, readers = self.rank * workers + worker, self.world * workers
        # the loader takes batches from its workers in turn: worker w made batches w, w+K, ...
        skip = (self.skip - worker + workers - 1) // workers if self.skip > worker else 0
        stream = self._batches(self._shuffled(self._samples(reader, readers), reader))
        for i, batch in enumerate(stream):
            if i >= skip:  # skipped batches are never augmented nor given points: cheap
                yield collate([self._prepare(epoch, row) for epoch, row in batch])


def collate(batch: list[dict]) -> dict:
    """Pad a list of samples into tensors (see :class:`TokenStream` for the layout)."""
    T = max(len(s["seq"]) for s in batch) - 1
    idx = torch.full((len(batch), T), PAD, dtype=torch.long)
    targets = torch.full((len(batch), T), IGNORE, dtype=torch.long)
    for i, s in enumerate(batch):
        seq = torch.from_numpy(s["seq"])
        idx[i, : len(seq) - 1] = seq[:-1]
        targets[i, : len(seq) - 1] = seq[1:]
    points = torch.from_numpy(np.stack([s["points"] for s in batch]))
    return {"idx": idx, "targets": targets, "points": points, "uids": [s["uid"] for s in batch]}


# ---------------------------------------------------------------------------- checkpoints


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to ``lr``, then cosine decay to ``lr * min_lr_ratio`` at ``max_steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.max_steps - cfg.warmup_steps)
    t = min(1.0, (step - cfg.warmup_steps) / span)
    lo = cfg.lr * cfg.min_lr_ratio
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * t))


def checkpoint_steps(run_dir) -> list[int]:
    """Steps that have a complete checkpoint (weights and meta) in ``run_dir``, ascending."""
    run = Path(run_dir)
    steps = []
    for meta in run.glob("meta_*.json"):
        step = int(meta.stem.split("_")[1])
        if (run / f"model_{step:06d}.pt").exists():
            steps.append(step)
    return sorted(steps)


def load_checkpoint(run_dir, step: int | None = None, device="cpu") -> tuple[MeshTransformer, dict]:
    """The model and meta of a run's checkpoint (the latest when ``step`` is None).

    Raises
    ------
    FileNotFoundError
        When ``run_dir`` holds no complete checkpoint.
    ValueError
        When the checkpoint's vocabulary is not this bptdata's.
    """
    steps = checkpoint_steps(run_dir)
    if not steps:
        raise FileNotFoundError(f"{run_dir}: no checkpoint (model_<step>.pt + meta_<step>.json)")
    step = steps[-1] if step is None else step
    meta = json.loads((Path(run_dir) / f"meta_{step:06d}.json").read_text())
    want = vocab_meta()
    if meta.get("vocab") != want:
        raise ValueError(f"{run_dir}: checkpoint vocabulary {meta.get('vocab')} is not {want}")
    model = MeshTransformer(ModelConfig.from_dict(meta["model"]))
    state = torch.load(
        Path(run_dir) / f"model_{step:06d}.pt", map_location=device, weights_only=True
    )
    model.load_state_dict(state)
    return model.to(device), meta


def vocab_meta() -> dict:
    return {
        "size": VOCAB_SIZE,
        "block_size": BLOCK_SIZE,
        "offset_size": OFFSET_SIZE,
        "eos": EOS,
        "bos": BOS,
        "pad": PAD,
        "num_ids": NUM_IDS,
    }


def _save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


# ---------------------------------------------------------------------------- the loop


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


def train(
    data_dir,
    out_dir,
    config: str | os.PathLike | dict | None = None,
    max_steps: int | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    device: str | None = None,
    log: Callable[[str], None] | None = None,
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
        TOML config (see :func:`load_config`); ``tiny`` when None.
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

    Returns
    -------
    dict with ``step`` (the last step), ``losses`` (training loss per step this call ran),
    ``val_loss`` (last validation loss or None) and ``checkpoint`` (the last one written).
    """
    mcfg, tcfg = load_config(config)
    if max_steps is not None:
        tcfg.max_steps = max_steps
    rank, local_rank, world, own_group = _setup_ddp()
    if device is None:
        device = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    bf16 = tcfg.precision == "bf16" or (tcfg.precision == "auto" and dev.type == "cuda")
    autocast = (
        torch.autocast(device_type=dev.type, dtype=torch.bfloat16)
        if bf16
        else contextlib.nullcontext()
    )
    out = Path(out_dir)
    is_main = rank == 0
    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    if not is_main:
        say = lambda s: None  # noqa: E731
    manifest = load_manifest(data_dir)
    data_sha = manifest_sha256(data_dir)

    torch.manual_seed(tcfg.seed + rank)
    model = MeshTransformer(mcfg).to(dev)
    decay = [p for p in model.parameters() if p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.dim() < 2]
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
        step = checkpoint_steps(out)[-1]
        meta = json.loads((out / f"meta_{step:06d}.json").read_text())
        if meta["data"]["manifest_sha256"] != data_sha:
            raise DatasetError(
                f"{data_dir}: not the dataset {out} was trained on (manifest sha256 differs); "
                "use a new --out"
            )
        if meta["model"] != mcfg.to_dict():
            raise ValueError(f"{out}: checkpoint model config differs from the given config")
        changed = _changed_train_settings(meta.get("train", {}), asdict(tcfg))
        if changed:
            raise ValueError(
                f"{out}: the run was trained with other settings ({', '.join(changed)}); "
                "resume with the same config (only max_steps, the log/val/ckpt intervals, num_workers and compile may "
                "change) or use a new --out"
            )
        model.load_state_dict(
            torch.load(out / f"model_{step:06d}.pt", map_location=dev, weights_only=True)
        )
        state = torch.load(out / f"state_{step:06d}.pt", map_location=dev, weights_only=True)
        opt.load_state_dict(state["optimizer"])
        skipped_total = int(state["skipped"])
        rng_path = out / f"rng_{step:06d}_{rank}.pt"
        if rng_path.exists():
            rng = torch.load(rng_path, weights_only=True)
            torch.set_rng_state(rng["torch"])
            if "cuda" in rng and dev.type == "cuda":
                torch.cuda.set_rng_state(rng["cuda"])
        if (meta.get("world_size"), meta.get("num_workers")) != (world, tcfg.num_workers):
            say(
                f"note: resuming with {world} rank(s) x {tcfg.num_workers} worker(s), not as "
                f"saved ({meta.get('world_size')} x {meta.get('num_workers')}): the data order differs"
            )
        say(f"resumed {out} at step {step}")
    elif resume:
        say(f"{out}: no checkpoint to resume; starting at step 0")
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(
            json.dumps({"model": mcfg.to_dict(), "train": asdict(tcfg)}, indent=2) + "\n"
        )

    raw_model = model
    if tcfg.compile:
        model = torch.compile(model)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None
        )

    def stream(split: str, skip: int = 0) -> TokenStream:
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

    def loader(ds: TokenStream, workers: int) -> DataLoader:
        return DataLoader(
            ds,
            batch_size=None,
            num_workers=workers,
            pin_memory=dev.type == "cuda",
            prefetch_factor=4 if workers else None,
            # its own seed source: creating a loader must not draw from the global RNG that
            # dropout uses (a resumed run creates it at another point of that stream)
            generator=torch.Generator().manual_seed(tcfg.seed),
        )

    has_val = tcfg.val_fraction > 0 and any(
        is_val(u, tcfg.val_fraction)
        for shard in shard_paths(data_dir)
        for u in pq.read_table(shard, columns=["uid"]).column("uid").to_pylist()
    )

    def validate() -> float | None:
        if not has_val:
            return None
        raw_model.eval()
        total = torch.zeros(2, dtype=torch.float64, device=dev)
        with torch.no_grad():
            for i, b in enumerate(loader(stream("val"), 0)):
                if i >= tcfg.val_batches:
                    break
                with autocast:
                    _, loss = raw_model(
                        b["idx"].to(dev), b["points"].to(dev), b["targets"].to(dev), reduction="sum"
                    )
                total[0] += loss.double()
                total[1] += (b["targets"] != IGNORE).sum()
        raw_model.train()
        _all_sum(total, world)
        return float(total[0] / total[1]) if total[1] > 0 else None

    def save(step: int, val_loss: float | None) -> Path:
        if is_main:
            _save(raw_model.state_dict(), out / f"model_{step:06d}.pt")
            _save(
                {"optimizer": opt.state_dict(), "step": step, "skipped": skipped_total},
                out / f"state_{step:06d}.pt",
            )
        if world > 1:
            dist.barrier()  # the folder exists before other ranks write
        _save(_rng_state(), out / f"rng_{step:06d}_{rank}.pt")
        if world > 1:
            dist.barrier()
        if is_main:
            meta = {
                "step": step,
                "model": mcfg.to_dict(),
                "train": asdict(tcfg),
                "vocab": vocab_meta(),
                "max_len": mcfg.block_size,
                "max_tokens": mcfg.block_size - 2,
                "data": {
                    "path": str(Path(data_dir).resolve()),
                    "manifest_sha256": data_sha,
                    "kept": manifest.get("counts", {}).get("kept"),
                },
                "val_loss": val_loss,
                "world_size": world,
                "num_workers": tcfg.num_workers,
                "bptdata_version": __version__,
            }
            tmp = out / f"meta_{step:06d}.json.tmp"
            tmp.write_text(json.dumps(meta, indent=2) + "\n")
            os.replace(tmp, out / f"meta_{step:06d}.json")  # written last: marks it complete
        return out / f"model_{step:06d}.pt"

    end = tcfg.max_steps if stop_after is None else min(stop_after, tcfg.max_steps)
    say(
        f"model {raw_model.num_params() / 1e6:.2f}M params, {world} rank(s), device {dev}, "
        f"{'bf16' if bf16 else 'fp32'}, steps {step}..{end} of {tcfg.max_steps}"
    )
    losses: list[float] = []
    val_loss, ckpt = None, None
    log_f = open(out / "log.jsonl", "a") if is_main else None  # noqa: SIM115
    batches = iter(loader(stream("train", skip=step), tcfg.num_workers))
    t0, tok_window, start_step = time.time(), 0, step
    model.train()
    try:
        while step < end:
            lr = lr_at(step, tcfg)
            for g in opt.param_groups:
                g["lr"] = lr
            b = next(batches)
            idx, targets = (
                b["idx"].to(dev, non_blocking=True),
                b["targets"].to(dev, non_blocking=True),
            )
            points = b["points"].to(dev, non_blocking=True)
            ntok = _all_sum((targets != IGNORE).sum().double(), world)
            with autocast:
                _, loss_sum = model(idx, points, targets, reduction="sum")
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
                    json.dumps({"step": step, "loss": loss, "lr": lr, "tokens": int(ntok)}) + "\n"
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
                val_loss = validate()
                if val_loss is not None:
                    say(f"step {step} val loss {val_loss:.4f}")
            if step % tcfg.ckpt_every == 0 or step == end:
                ckpt = save(step, val_loss)
    finally:
        if log_f:
            log_f.close()
        if own_group:
            dist.destroy_process_group()
    return {"step": step, "losses": losses, "val_loss": val_loss, "checkpoint": ckpt}
