"""The sandbox children an ingest run parses files in (:mod:`bptdata.run.sandbox`)."""

from __future__ import annotations

from ..run.sandbox import sandbox_pool
from .config import Pipeline


def preload(cfg: Pipeline) -> tuple[str, ...]:
    """Native modules the sandbox child needs (imported before its memory limit applies)."""
    return ("fast_simplification",) + (("pymeshlab",) if cfg.metrics.topology else ())


def ingest_pool(cfg: Pipeline, run: str = "ingest", create: bool = True):
    """The sandbox pool of ``run`` in this process, with ``cfg``'s memory limit and modules.

    ``create=False``: None when this process has no such pool (a Ray worker, a direct call).
    """
    return sandbox_pool(run, cfg.load.max_memory_mb, preload(cfg), create)


def write_timeout(cfg: Pipeline) -> float:
    """Seconds a unit's write or a rewrite may take: bptdata's own work, not a file's.

    ``load.timeout_s`` is a budget per file; writing a unit of big meshes can take longer, so it
    gets ten times that and at least 10 minutes, which only a stuck disk should reach.
    """
    return max(600.0, 10.0 * cfg.load.timeout_s)
