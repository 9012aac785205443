"""The near-duplicate step of ingest: after exact de-duplication, over every kept row.

:func:`signature_rows` runs where a unit's records are (its child, beside the quantized mesh):
one :class:`~bptdata.neardup.Signature` per kept record. :func:`near_duplicates` runs once, at
the commit, over the signatures of every unit: it returns the ``group`` of every kept row
(the uid of its group's representative, the first of the group in discovery order) and, in
``reject`` mode, the rows to drop as ``near_duplicate`` with a detail naming the kept source
and the similarity. Both depend on the rows alone, never on the order units ran in.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..neardup import Signature, signature
from ..neargroups import find_groups
from ..record import MeshRecord
from .dedup import source_label


@dataclass(slots=True)
class NearRow:
    """What the commit needs of one kept row: where it is, its order, its signature."""

    uid: str
    source: str
    root: int
    signature: Signature | None


def signature_rows(records: list[MeshRecord]) -> list[NearRow]:
    """One :class:`NearRow` per kept record of a unit."""
    return [NearRow(r.uid, r.source, r.root, signature(r.vertices, r.faces)) for r in records]


def near_duplicate_detail(label: str, similarity: float) -> str:
    """A near-duplicate reject's detail: the kept row's :func:`source_label`, the similarity."""
    return f"near-duplicate of {label} (kept), similarity {similarity:.3f}"


def near_duplicates(rows: list[NearRow], roots: int = 1, reject: bool = True):
    """Groups over every kept row of a run, and the rows ``reject`` mode drops.

    Parameters
    ----------
    rows : list of NearRow
        Every kept row (after exact de-duplication), in any order.
    roots : int
        The number of input roots (how a detail names a source: :func:`source_label`).
    reject : bool
        Drop near-duplicates (the preset's ``reject``), else keep and group them.

    Returns
    -------
    groups : dict uid -> group
        The uid of each row's representative (its own where it has no near-duplicate).
    drops : dict uid -> detail
        The rows to reject as ``near_duplicate`` (empty unless ``reject``).
    """
    keys = [(r.root, r.source) for r in rows]  # discovery order
    g = find_groups([r.signature for r in rows], keys, reject=reject)
    groups = {r.uid: rows[g.group[i]].uid for i, r in enumerate(rows)}
    drops = {}
    for i, r in enumerate(rows):
        j = int(g.match[i])
        if j >= 0:
            kept = rows[j]
            drops[r.uid] = near_duplicate_detail(
                source_label(kept.source, kept.root, roots), float(g.score[i])
            )
    return groups, drops
