"""Training configs: a ``[model]`` and a ``[train]`` table, bundled (``tiny``, ``paper``,
``release``) or any TOML file with the same tables."""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

from .model import ModelConfig
from .release import ReleaseConfig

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
    """Model and train configs from a TOML file, a bundled name (``tiny``, ``paper``,
    ``release``) or a dict.

    The TOML (or dict) has a ``[model]`` table of :class:`~bptdata.train.model.ModelConfig`
    fields (or, with ``kind = "release"``, of :class:`~bptdata.train.release.ReleaseConfig`
    fields) and a ``[train]`` table of :class:`TrainConfig` fields; missing fields keep their
    defaults.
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
    model = d.get("model", {})
    # kind "release": the authors' architecture (sizes usually come from the --init file)
    cls = ReleaseConfig if model.get("kind") == "release" else ModelConfig
    return cls.from_dict(model), TrainConfig.from_dict(d.get("train", {}))
