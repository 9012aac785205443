"""Ingest pipeline configuration: a preset TOML file resolved into one frozen dataclass.

Presets live in the top-level ``pipelines/`` folder (``default.toml``, ``strict.toml``,
``reference.toml``), which the wheel ships as the package ``bptdata.pipelines``; any other TOML
file with the same sections can be passed by path. Every key has a default here, so a file may
set only what it changes; an unknown key is an error naming the file and the key.

Example
-------
>>> from bptdata.ingest.config import load_pipeline
>>> cfg = load_pipeline("reference")
>>> cfg.quantize.drop_duplicate_faces, cfg.dedup.enabled, cfg.filters.rules, cfg.neardup.mode
(False, False, (), 'off')
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from ..config_table import ConfigError, bounded, choice, from_table


def preset_dir() -> Path:
    """The shipped presets: the top-level ``pipelines/`` folder, installed as the package
    ``bptdata.pipelines`` (a source tree that is not installed: that folder itself)."""
    try:
        return Path(str(resources.files("bptdata.pipelines")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "pipelines"


#: file extensions read (lower case; compressed archives included): trimesh's, and FBX, USD and
#: Blender files through their own packages (bptdata.io.load.NATIVE)
MESH_EXTENSIONS = (
    "3dxml",
    "3mf",
    "blend",
    "ctm",
    "dae",
    "fbx",
    "glb",
    "gltf",
    "obj",
    "off",
    "ply",
    "stl",
    "usd",
    "usda",
    "usdc",
    "usdz",
    "xaml",
    "zae",
    "zip",
    "bz2",
    "tar.gz",
    "tar.bz2",
)


class PipelineError(ConfigError):
    """A preset that cannot be found or read; the message names the file and the key."""


@dataclass(frozen=True)
class DiscoverConfig:
    extensions: tuple[str, ...] = MESH_EXTENSIONS
    files_per_unit: int = bounded(16, low=1)


@dataclass(frozen=True)
class LoadConfig:
    max_file_bytes: int = bounded(256 * 1024 * 1024, low=1)
    max_faces: int = bounded(500_000, low=1)
    timeout_s: float = bounded(60.0, low=0, above=True)
    max_memory_mb: int = bounded(8192, low=0)  # 0: no limit
    # "drop": load the geometry without the reference
    unsafe_reference: str = choice("reject", ("reject", "drop"))


@dataclass(frozen=True)
class QuantizeConfig:
    bits: int = bounded(7, low=1, high=15)  # vertices are stored as int16
    drop_duplicate_faces: bool = True


@dataclass(frozen=True)
class MetricsConfig:
    decimate_fraction: float = bounded(0.1, low=0, high=1, above=True)
    decimate_min_faces: int = 8000
    decimate_max_edge_cv: float = 0.65
    topology: bool = False


@dataclass(frozen=True)
class FilterConfig:
    rules: tuple[str, ...] = (
        "too_few_faces",
        "quantization_collapse",
        "nonmanifold",
        "too_many_parts",
        "dense_uniform",
        "mc_lattice",
        "overtessellated",
        "decimated_scan",
    )
    min_faces: int = 4
    max_collapsed_share: float = bounded(0.6, high=1)
    max_nonmanifold_edge_share: float = bounded(0.5, high=1)
    max_components: int = bounded(2000, low=1)
    dense_min_faces: int = 2000
    dense_max_edge_cv: float = 0.40
    dense_max_valence_std: float = 1.5
    lattice_min_faces: int = 1000
    max_lattice_share: float = bounded(0.5, high=1)
    overtessellated_min_faces: int = 8000
    min_decimation_residual: float = 0.0045
    overtessellated_max_edge_cv: float = 0.65
    quality_min_faces: int = 150
    min_quality: float = 0.20
    # the quality model's file ("": the shipped one); scripts/fit_quality.py --out writes one
    quality_model: str = ""
    quality_model_sha256: str = ""  # filled when read: a resume compares the model's bytes


@dataclass(frozen=True)
class DedupConfig:
    enabled: bool = True


@dataclass(frozen=True)
class NeardupConfig:
    """Near-duplicates (docs/neardup.md): ``reject`` keeps one row per group (the first in
    discovery order) and rejects the others as ``near_duplicate``; ``group`` keeps them all;
    both write the ``group`` column. ``off``: no search, no column."""

    mode: str = choice("group", ("reject", "group", "off"))


@dataclass(frozen=True)
class ReviewConfig:
    """A curator's decisions (``bptdata review``) that ingest applies by file sha256.

    ``overrides``: the decisions file (a TOML's relative path is relative to the TOML file);
    ``decisions``: what it held when the run started, ``(sha256, keep or reject, note)``
    sorted, filled by :func:`bptdata.ingest.overrides.with_overrides` (a resume compares them).
    """

    overrides: str = ""
    decisions: tuple[tuple[str, str, str], ...] = ()


@dataclass(frozen=True)
class Pipeline:
    """A fully resolved ingest configuration (what the manifest records)."""

    name: str = "default"
    discover: DiscoverConfig = field(default_factory=DiscoverConfig)
    load: LoadConfig = field(default_factory=LoadConfig)
    quantize: QuantizeConfig = field(default_factory=QuantizeConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    filters: FilterConfig = field(default_factory=FilterConfig)
    dedup: DedupConfig = field(default_factory=DedupConfig)
    neardup: NeardupConfig = field(default_factory=NeardupConfig)
    review: ReviewConfig = field(default_factory=ReviewConfig)

    def to_dict(self) -> dict:
        """The configuration as plain JSON-able data (tuples become lists)."""
        return dataclasses.asdict(self)


_SECTIONS = {
    "discover": DiscoverConfig,
    "load": LoadConfig,
    "quantize": QuantizeConfig,
    "metrics": MetricsConfig,
    "filters": FilterConfig,
    "dedup": DedupConfig,
    "neardup": NeardupConfig,
    "review": ReviewConfig,
}


def preset_names() -> list[str]:
    """Names of the shipped presets (``default``, ``strict``, ``reference``)."""
    return sorted(p.stem for p in preset_dir().glob("*.toml"))


def find_pipeline(name_or_path: str | os.PathLike) -> Path:
    """The TOML file of a preset name (``default``) or an existing path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in str(name_or_path) or p.is_file():
        if not p.is_file():
            raise PipelineError(f"{p}: no such pipeline file")
        return p
    cand = preset_dir() / f"{name_or_path}.toml"
    if cand.is_file():
        return cand
    raise PipelineError(
        f"unknown pipeline {str(name_or_path)!r}; presets: {', '.join(preset_names())} "
        "(or pass a path to a .toml file)"
    )


#: keys bptdata fills when it reads the file a key names; a TOML cannot set them
_FILLED = {("review", "decisions"), ("filters", "quality_model_sha256")}


def with_overrides(
    cfg: Pipeline, path: str | os.PathLike, where: str | os.PathLike | None = None
) -> Pipeline:
    """``cfg`` with the decisions of the file ``path`` (``where``: the TOML that named it).

    Raises
    ------
    PipelineError
        When the file is missing or a line of it is not a decision (naming file and line).
    """
    from ..review.decisions import DecisionsError, read_decisions  # late: only where named

    try:
        got = read_decisions(path)
    except (FileNotFoundError, DecisionsError) as exc:
        prefix = f"{where}: [review] overrides: " if where else ""
        raise PipelineError(prefix + str(exc)) from None
    decisions = tuple(sorted((sha, d, note) for sha, (d, note) in got.items()))
    return dataclasses.replace(cfg, review=ReviewConfig(os.fspath(path), decisions))


def with_quality_model(
    cfg: Pipeline, path: str | os.PathLike, where: str | os.PathLike | None = None
) -> Pipeline:
    """``cfg`` scoring with the quality model in ``path`` (its sha256 recorded).

    Raises
    ------
    PipelineError
        When the file cannot be read or was fitted on other features.
    """
    import hashlib

    from ..quality_model import load_model  # late: numpy, only where a model is named

    try:
        load_model(os.fspath(path))
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except (OSError, ValueError) as exc:
        prefix = f"{where}: [filters] quality_model: " if where else ""
        raise PipelineError(prefix + str(exc)) from None
    filters = dataclasses.replace(
        cfg.filters, quality_model=os.fspath(path), quality_model_sha256=digest
    )
    return dataclasses.replace(cfg, filters=filters)


def load_pipeline(name_or_path: str | os.PathLike = "default") -> Pipeline:
    """Read a preset by name or a TOML file by path into a frozen :class:`Pipeline`.

    Raises
    ------
    PipelineError
        When the file is missing, is not valid TOML, or holds an unknown key or a bad value.
    """
    path = find_pipeline(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise PipelineError(f"{path}: cannot read pipeline: {exc}") from exc
    name = data.pop("name", path.stem)
    parts = {}
    for section, values in data.items():
        if section not in _SECTIONS:
            raise PipelineError(
                f"{path}: unknown section [{section}]; known: {', '.join(_SECTIONS)}"
            )
        filled = [k for k in values if (section, k) in _FILLED] if isinstance(values, dict) else []
        if filled:
            raise PipelineError(
                f"{path}: unknown key [{section}] {filled[0]}: bptdata fills it when it reads "
                "the file the section names"
            )
        parts[section] = from_table(_SECTIONS[section], values, str(path), section, PipelineError)
    cfg = Pipeline(name=str(name), **parts)
    if cfg.filters.quality_model:  # a TOML's relative path is relative to the TOML file
        cfg = with_quality_model(cfg, path.parent / cfg.filters.quality_model, where=path)
    if cfg.review.overrides:  # read now: the run applies what the file holds when it starts
        cfg = with_overrides(cfg, path.parent / cfg.review.overrides, where=path)
    from .filters import RULES  # late: filters imports this module for its type hints only

    unknown = [r for r in cfg.filters.rules if r not in RULES]
    if unknown:
        raise PipelineError(f"{path}: unknown filter rule(s) {unknown}; known: {', '.join(RULES)}")
    dotted = [e for e in cfg.discover.extensions if e.startswith(".") or e != e.lower()]
    if dotted:
        raise PipelineError(
            f"{path}: [discover] extensions are lower case, without the dot ({dotted[0]!r}: "
            f"write {dotted[0].lstrip('.').lower()!r})"
        )
    return cfg
