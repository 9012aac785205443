"""Training configs: a ``[model]`` and a ``[train]`` table, bundled (``tiny``, ``paper``,
``release``) or a TOML file that names a bundled ``base`` and overrides some of its fields."""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..config_table import ConfigError, bounded, choice, from_table
from ..split import VAL_FRACTION
from .model import ModelConfig
from .release import ReleaseConfig

#: the bundled training configs (tiny, paper), inside the installed package
CONFIG_DIR = Path(str(resources.files("bptdata.train") / "configs"))


@dataclass
class TrainConfig:
    """Optimization and data settings; the TOML configs' ``[train]`` table sets these fields."""

    max_steps: int = bounded(2000, low=1)  # optimizer steps; the cosine schedule ends here
    # token budget per rank and step (padded positions counted)
    batch_tokens: int = bounded(4096, low=1)
    max_batch: int = bounded(32, low=1)  # at most this many sequences per rank and step
    lr: float = bounded(1e-4, low=0, above=True)  # paper, section 5
    beta1: float = bounded(0.9, high=1, below=True)
    beta2: float = bounded(0.99, high=1, below=True)
    weight_decay: float = 0.1  # on matrices and embeddings only
    min_lr_ratio: float = bounded(0.1, high=1)  # the cosine decays to lr * this
    warmup_steps: int = 100
    grad_clip: float = bounded(1.0, low=0, above=True)
    augment: bool = False  # per-axis scale, re-quantize, re-tokenize
    scale_low: float = bounded(0.95, low=0, above=True)  # the release's augmentation range
    scale_high: float = bounded(1.05, low=0, above=True)
    shuffle: bool = True  # units per epoch and rows through a buffer
    shuffle_buffer: int = 256
    num_workers: int = 2  # data loader workers per rank
    val_fraction: float = bounded(
        VAL_FRACTION, high=1, below=True
    )  # share of uids held out (by hash)
    val_every: int = bounded(500, low=1)
    val_batches: int = 20  # per rank
    ckpt_every: int = bounded(1000, low=1)
    log_every: int = bounded(10, low=1)
    seed: int = 0
    compile: bool = False  # torch.compile the model (GPU)
    # auto: bf16 on GPU, fp32 on CPU
    precision: str = choice("auto", ("auto", "bf16", "fp32"))


def bundled_names() -> list[str]:
    """Names of the bundled configs (``tiny``, ``paper``, ...), the bases a config may name."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None


def _bundled(name: str) -> dict:
    path = CONFIG_DIR / f"{name}.toml"
    if not path.is_file():
        raise FileNotFoundError(f"{name}: no such config file or bundled config {bundled_names()}")
    return _read_toml(path)


def _merge(base: dict, overrides: dict, where: str) -> dict:
    """The base's tables with the overrides' fields replacing theirs."""
    unknown = set(overrides) - {"model", "train", "base"}
    if unknown:
        raise ValueError(f"{where}: unknown tables {sorted(unknown)} (want [model] and [train])")
    out = {}
    for table in ("model", "train"):
        part = overrides.get(table, {})
        if not isinstance(part, dict):
            raise ValueError(f"{where}: [{table}] is not a table")
        under = base.get(table, {})
        if table == "model" and part.get("kind", under.get("kind")) != under.get("kind"):
            under = {}  # another architecture: none of the base's model fields apply
        out[table] = {**under, **part}
    return out


def resolve_config(config: str | os.PathLike | dict | None = None) -> dict:
    """The ``{"model": ..., "train": ...}`` tables a config means, its base's fields overridden.

    A bundled name (``tiny``, ``paper``) is a base as it is. Any other config, a TOML file or a
    dict, names its base (``base = "tiny"`` at the top of the file) and overrides only the
    fields it sets: a model or loop is never made of the dataclasses' defaults by omission.
    """
    if config is None:
        config = "tiny"
    if isinstance(config, dict):
        d, where = config, "config"
    else:
        path = Path(config)
        if not path.exists() and "/" not in str(config) and not str(config).endswith(".toml"):
            return _merge({}, _bundled(str(config)), str(config))
        if not path.is_file():
            raise FileNotFoundError(
                f"{config}: no such config file or bundled config {bundled_names()}"
            )
        d, where = _read_toml(path), str(path)
    _merge({}, d, where)  # unknown tables and keys first: the more specific errors
    base = d.get("base")
    known = isinstance(base, str) and base in bundled_names()
    under = _bundled(base) if known else {}
    kind = d.get("model", {}).get("kind", under.get("model", {}).get("kind"))
    for table in ("model", "train"):  # the file's own values typed and range-checked first
        cls = _model_class({"kind": kind}) if table == "model" else TrainConfig
        from_table(cls, d.get(table, {}), where, table)
    if not isinstance(base, str):
        raise ValueError(
            f'{where}: names no base; start it with base = "tiny" (or one of '
            f"{bundled_names()}): its tables then override only the fields they set"
        )
    if not known:
        raise ValueError(f"{where}: base {base!r} is not a bundled config {bundled_names()}")
    return _merge(under, d, where)


def _model_class(model: dict) -> type:
    """``kind = "release"``: the authors' architecture (sizes usually from the --init file)."""
    return ReleaseConfig if model.get("kind") == "release" else ModelConfig


def model_config(d: dict, where: str = "config") -> ModelConfig | ReleaseConfig:
    """The model config of a ``[model]`` table or a checkpoint's ``model`` entry, checked."""
    return from_table(_model_class(d), d, where, "model")


def load_config(config: str | os.PathLike | dict | None = None) -> tuple[ModelConfig, TrainConfig]:
    """Model and train configs from a bundled name (``tiny``, ``paper``, ``release``), a TOML
    file or a dict.

    See :func:`resolve_config`: a file or dict names a bundled ``base`` and overrides fields of
    its ``[model]`` (:class:`~bptdata.train.model.ModelConfig`, or with ``kind = "release"``
    :class:`~bptdata.train.release.ReleaseConfig`) and ``[train]`` (:class:`TrainConfig`)
    tables.
    """
    d = resolve_config(config)
    where = "config" if isinstance(config, dict) or config is None else str(config)
    tcfg = from_table(TrainConfig, d["train"], where, "train")
    if tcfg.scale_low > tcfg.scale_high:
        raise ConfigError(
            f"{where}: [train] scale_low ({tcfg.scale_low}) is above scale_high ({tcfg.scale_high})"
        )
    return model_config(d["model"], where), tcfg
