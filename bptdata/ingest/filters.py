"""Quality filters: named pure rules over a mesh's metrics, each returning a reason code or None.

A rule reads the metrics of :func:`bptdata.metrics.measure` and the thresholds of the pipeline's
``[filters]`` section (:class:`bptdata.ingest.config.FilterConfig`); the pipeline file lists which rules
run, in order, and the first that fires names the reject. docs/pipeline.md ("Filters") gives the
signals and how the thresholds of ``pipelines/default.toml`` were calibrated on ../shared/corpus.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from ..quality_model import explain, load_model

if TYPE_CHECKING:  # for the annotations only: config imports this module (its rule names)
    from .config import FilterConfig


def _lt(x: float, t: float) -> bool:
    return x is not None and not math.isnan(x) and x < t


def _gt(x: float, t: float) -> bool:
    return x is not None and not math.isnan(x) and x > t


def too_few_faces(m: dict, t: FilterConfig) -> str | None:
    """Fewer faces than ``min_faces`` after quantization (a tetrahedron has 4)."""
    return "too_few_faces" if m["num_faces"] < t.min_faces else None


def quantization_collapse(m: dict, t: FilterConfig) -> str | None:
    """More than ``max_collapsed_share`` of the faces became degenerate at 7 bits."""
    return "quantization_collapse" if _gt(m["collapsed_share"], t.max_collapsed_share) else None


def nonmanifold(m: dict, t: FilterConfig) -> str | None:
    """More than ``max_nonmanifold_edge_share`` of the edges have three or more faces."""
    return "nonmanifold" if _gt(m["nonmanifold_edge_share"], t.max_nonmanifold_edge_share) else None


def too_many_parts(m: dict, t: FilterConfig) -> str | None:
    """More than ``max_components`` connected parts (debris, particle clouds, soups)."""
    return "too_many_parts" if m["components"] > t.max_components else None


def dense_uniform(m: dict, t: FilterConfig) -> str | None:
    """Many faces of near-equal edge length and narrow valence: scans, remeshes, marching cubes."""
    if m["num_faces"] < t.dense_min_faces:
        return None
    uniform = _lt(m["edge_length_cv"], t.dense_max_edge_cv)
    narrow = _lt(m["valence_std"], t.dense_max_valence_std)
    return "dense_uniform" if uniform and narrow else None


def mc_lattice(m: dict, t: FilterConfig) -> str | None:
    """Most vertices on a regular grid's edges: raw marching-cubes output."""
    if m["num_faces"] < t.lattice_min_faces:
        return None
    return "mc_lattice" if _gt(m["lattice_share"], t.max_lattice_share) else None


def overtessellated(m: dict, t: FilterConfig) -> str | None:
    """A quadric decimation to a tenth of the faces changes the surface almost nothing.

    Only with fairly uniform edges (``overtessellated_max_edge_cv``): low-poly artist meshes with
    a few big flat faces and many small detailed ones also decimate well, but their edge lengths
    vary a lot.
    """
    if m["num_faces"] < t.overtessellated_min_faces:
        return None
    small = _lt(m["decimation_residual"], t.min_decimation_residual)
    uniform = _lt(m["edge_length_cv"], t.overtessellated_max_edge_cv)
    return "overtessellated" if small and uniform else None


def decimated_scan(m: dict, t: FilterConfig) -> str | None:
    """A quality score (bptdata.quality_model) under ``min_quality``: a decimated scan or sculpt.

    Only from ``quality_min_faces`` faces: decimated scans have hundreds of faces at least, and
    a handful of faces says too little about who made them.
    """
    if m["num_faces"] < t.quality_min_faces:
        return None
    return "decimated_scan" if _lt(m["quality"], t.min_quality) else None


#: every rule by name, with the (metric, threshold) pairs its reject detail reports
RULES: dict[str, tuple[Callable[[dict, FilterConfig], str | None], list[tuple[str, str]]]] = {
    "too_few_faces": (too_few_faces, [("num_faces", "min_faces")]),
    "quantization_collapse": (quantization_collapse, [("collapsed_share", "max_collapsed_share")]),
    "nonmanifold": (nonmanifold, [("nonmanifold_edge_share", "max_nonmanifold_edge_share")]),
    "too_many_parts": (too_many_parts, [("components", "max_components")]),
    "dense_uniform": (
        dense_uniform,
        [("edge_length_cv", "dense_max_edge_cv"), ("valence_std", "dense_max_valence_std")],
    ),
    "mc_lattice": (mc_lattice, [("lattice_share", "max_lattice_share")]),
    "overtessellated": (
        overtessellated,
        [
            ("decimation_residual", "min_decimation_residual"),
            ("edge_length_cv", "overtessellated_max_edge_cv"),
        ],
    ),
    "decimated_scan": (decimated_scan, [("quality", "min_quality")]),
}
#: rules that read bptdata.quality's measures
NEEDS_QUALITY = {"decimated_scan"}
#: rules whose detail also names the measures behind the verdict
EXPLAIN = {"decimated_scan": explain}


def _fmt(x) -> str:
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def apply_filters(metrics: dict, cfg: FilterConfig, add_quality=None) -> tuple[str, str] | None:
    """Run the rules ``cfg.rules`` in order; the first that fires gives ``(reason, detail)``.

    ``add_quality``: when given, a function that adds the quality measures to ``metrics``,
    called once, before the first rule that reads them or when every rule passed (kept rows
    carry them): a mesh an earlier, cheaper rule rejects is not measured for them.

    Returns
    -------
    None when every rule passes.
    """
    pending = add_quality
    for name in cfg.rules:
        if pending is not None and name in NEEDS_QUALITY:
            pending()
            pending = None
        fn, shown = RULES[name]
        reason = fn(metrics, cfg)
        if reason:
            detail = ", ".join(
                f"{k}={_fmt(metrics[k])} ({th}={_fmt(getattr(cfg, th))})" for k, th in shown
            )
            if name in EXPLAIN:
                detail += "; lowest: " + EXPLAIN[name](metrics, model=load_model(cfg.quality_model))
            return reason, detail
    if pending is not None:
        pending()
    return None
