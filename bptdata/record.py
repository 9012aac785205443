"""The one record type that flows through bptdata's stages: a quantized mesh and what is known of it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(slots=True)
class MeshRecord:
    """A mesh on its way through the pipeline.

    Attributes
    ----------
    uid : str
        Hash of the canonical quantized mesh (:func:`bptdata.schema.mesh_uid`).
    source : str
        Path relative to its input root, POSIX separators.
    vertices : (V, 3) int16
        Quantized coordinates, reference order.
    faces : (F, 3) int32
        Vertex indices, reference order.
    metrics : dict
        Named measurements (str -> int or float), stored as columns.
    tokens, points, normals : optional arrays
        Filled by later stages (BPT ids (T,), surface points (N, 3), their normals (N, 3)).
    root : int
        Which input root ``source`` is under: an index into the manifest's ``inputs``.
    """

    uid: str
    source: str
    vertices: np.ndarray
    faces: np.ndarray
    metrics: dict = field(default_factory=dict)
    tokens: np.ndarray | None = None
    points: np.ndarray | None = None
    normals: np.ndarray | None = None
    root: int = 0


@dataclass(slots=True)
class Reject:
    """An input that did not make it: where it came from, at which stage, and why."""

    source: str
    stage: str
    reason: str
    detail: str = ""
    metrics: dict = field(default_factory=dict)
    root: int = 0  # which input root ``source`` is under (an index into the manifest's inputs)

    def as_row(self) -> dict:
        return {
            "source": self.source,
            "root": self.root,
            "stage": self.stage,
            "reason": self.reason,
            "detail": self.detail,
            "metrics": self.metrics,
        }
