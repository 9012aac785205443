"""Checkpoints in a run folder, in nanochat's layout.

``model_<step>.pt`` (weights), ``state_<step>.pt`` (optimizer, skipped steps),
``rng_<step>_<rank>.pt`` (each rank's RNG) and ``meta_<step>.json`` (model and train config,
vocabulary, maximum length, the data manifest's sha256), written last: its presence marks the
checkpoint complete. Everything loads with ``torch.load(weights_only=True)``. Saving, resuming
and loading for sampling go through :func:`save_checkpoint` and :func:`read_checkpoint`.
"""

from __future__ import annotations

import json
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from ..constants import BLOCK_SIZE, OFFSET_SIZE, VOCAB_SIZE
from ..dataset.write import write_bytes_atomic
from ..errors import named
from .model import BOS, EOS, NUM_IDS, PAD, MeshTransformer, ModelConfig


def vocab_meta() -> dict:
    """The token ids a checkpoint was trained with (checked on load)."""
    return {
        "size": VOCAB_SIZE,
        "block_size": BLOCK_SIZE,
        "offset_size": OFFSET_SIZE,
        "eos": EOS,
        "bos": BOS,
        "pad": PAD,
        "num_ids": NUM_IDS,
    }


def checkpoint_steps(run_dir) -> list[int]:
    """Steps that have a complete checkpoint (weights and meta) in ``run_dir``, ascending."""
    run = Path(run_dir)
    steps = []
    for meta in run.glob("meta_*.json"):
        step = int(meta.stem.split("_")[1])
        if (run / f"model_{step:06d}.pt").exists():
            steps.append(step)
    return sorted(steps)


class _Sink:
    """A file torch.save writes through that keeps the OSError of a failed write: torch turns
    it into ``RuntimeError: ... unexpected pos``, which names neither the file nor the cause."""

    def __init__(self, fh):
        self.fh, self.error = fh, None

    def write(self, data) -> int:
        try:
            return self.fh.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.fh.flush()


def _save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    sink = None
    try:
        with open(tmp, "wb") as fh:
            sink = _Sink(fh)
            torch.save(obj, sink)
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)  # a full disk leaves no half checkpoint behind
        if isinstance(exc, OSError):
            raise named(exc, path) from exc
        if sink is not None and sink.error is not None:
            raise named(sink.error, path) from exc
        raise


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read (truncated, damaged); the message names it."""


def _load(path: Path, device="cpu"):
    """``torch.load`` of one checkpoint file, its failure named."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(
            f"{path}: missing; the checkpoint is incomplete: delete its meta_*.json to use "
            "the one before it"
        ) from None
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as exc:
        if isinstance(exc, OSError) and exc.errno not in (None, 22):
            raise  # a real OS error (permission, I/O) is not the file's damage
        step = path.stem.split("_")[1]
        raise CheckpointError(
            f"{path}: truncated or damaged ({type(exc).__name__}); delete the files of step "
            f"{step} (model_/state_/rng_/meta_{step}*) to use the checkpoint before it, or "
            "--step N"
        ) from None


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def save_checkpoint(
    run_dir,
    step: int,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    state: dict,
    meta: dict,
    rank: int = 0,
    world: int = 1,
) -> Path:
    """Write ``step``'s checkpoint; call it on every rank.

    Rank 0 writes the weights, ``state`` with the optimizer's state added, then ``meta`` (with
    ``step`` and the vocabulary added) last; every rank writes its RNG state. Returns the
    weights' path.
    """
    out = Path(run_dir)
    if rank == 0:
        _save(model.state_dict(), out / f"model_{step:06d}.pt")
        _save(
            {**state, "optimizer": optimizer.state_dict(), "step": step},
            out / f"state_{step:06d}.pt",
        )
    if world > 1:
        dist.barrier()  # the folder exists before other ranks write
    _save(_rng_state(), out / f"rng_{step:06d}_{rank}.pt")
    if world > 1:
        dist.barrier()
    if rank == 0:
        text = json.dumps({"step": step, **meta, "vocab": vocab_meta()}, indent=2) + "\n"
        write_bytes_atomic(text.encode(), out / f"meta_{step:06d}.json")  # last: marks it done
    return out / f"model_{step:06d}.pt"


@dataclass
class Checkpoint:
    """What :func:`read_checkpoint` found: ``state`` and ``rng`` only when asked for a rank."""

    step: int
    meta: dict
    weights: dict
    state: dict | None = None
    rng: dict | None = None


def read_checkpoint(run_dir, step: int | None = None, device="cpu", rank: int | None = None):
    """Read a run's checkpoint (the latest when ``step`` is None).

    With ``rank`` (resuming), also the optimizer state and that rank's RNG state (None when the
    run had fewer ranks).

    Raises
    ------
    FileNotFoundError
        When ``run_dir`` holds no complete checkpoint.
    ValueError
        When the checkpoint's vocabulary is not this bptdata's.
    CheckpointError
        When one of its files is truncated or damaged (names the file and what to do).
    """
    run = Path(run_dir)
    steps = checkpoint_steps(run)
    if not steps:
        raise FileNotFoundError(f"{run_dir}: no checkpoint (model_<step>.pt + meta_<step>.json)")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise FileNotFoundError(f"{run_dir}: no checkpoint of step {step} (have {steps})")
    meta_path = run / f"meta_{step:06d}.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (UnicodeDecodeError, ValueError) as exc:
        raise CheckpointError(f"{meta_path}: damaged ({exc}); delete it") from None
    if meta.get("vocab") != vocab_meta():
        raise ValueError(
            f"{run_dir}: checkpoint vocabulary {meta.get('vocab')} is not {vocab_meta()}"
        )

    ck = Checkpoint(step, meta, _load(run / f"model_{step:06d}.pt", device))
    if rank is not None:
        ck.state = _load(run / f"state_{step:06d}.pt", device)
        rng_path = run / f"rng_{step:06d}_{rank}.pt"
        ck.rng = _load(rng_path) if rng_path.exists() else None
    return ck


def build_model(cfg) -> torch.nn.Module:
    """An untrained model of a config (or its dict): bptdata's, or the release architecture."""
    from .release import ReleaseConfig, ReleaseModel

    if isinstance(cfg, dict):
        kind = ReleaseConfig if cfg.get("kind") == "release" else ModelConfig
        cfg = kind.from_dict(cfg)
    return ReleaseModel(cfg) if isinstance(cfg, ReleaseConfig) else MeshTransformer(cfg)


def load_checkpoint(run_dir, step: int | None = None, device="cpu") -> tuple[torch.nn.Module, dict]:
    """The model and meta of a run's checkpoint (the latest when ``step`` is None), for sampling
    or evaluation; a release file (``bpt-8-16-500m.pt``, or an export) loads through
    :func:`~bptdata.train.release_io.load_release`. Raises as :func:`read_checkpoint`."""
    if Path(run_dir).is_file():
        from .release_io import load_release

        model = load_release(run_dir, device)
        return model, {"step": None, "model": model.config.to_dict(), "file": str(run_dir)}
    ck = read_checkpoint(run_dir, step, device)
    model = build_model(ck.meta["model"])
    model.load_state_dict(ck.weights)
    return model.to(device), ck.meta


def read_init(path, mcfg):
    """The config and weights a run starts from with ``--init``: a bptdata run's latest
    checkpoint (its model config), or a release file (the sizes off its tensors, the rest of
    ``mcfg``, which must be of the release kind). Returns ``(config, state_dict)``."""
    from .release import ReleaseConfig

    want = "release" if isinstance(mcfg, ReleaseConfig) else "bptdata"
    if Path(path).is_file():
        from .release_io import check_state_dict, read_release, release_config

        if want != "release":
            raise ValueError(f"--init {path}: a release file; fine-tune it with --config release")
        sd, file_cfg = read_release(path)
        keep = {"num_points": mcfg.num_points, "grad_checkpoint": mcfg.grad_checkpoint}
        cfg = release_config(sd, file_cfg, where=str(path), **keep)
        with torch.device("meta"):
            check_state_dict(build_model(cfg), sd, str(path))
        return cfg, sd
    ck = read_checkpoint(path)
    have = ck.meta["model"].get("kind", "bptdata")
    if have != want:
        raise ValueError(f"--init {path}: a {have}-architecture run, the config is {want}")
    return type(mcfg).from_dict(ck.meta["model"]), ck.weights
