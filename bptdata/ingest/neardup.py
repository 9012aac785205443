"""The near-duplicate step of ingest: after exact de-duplication, over every kept row.

:func:`signature_rows` runs where a unit's records are (its child, beside the quantized mesh):
one :class:`~bptdata.neardup.Signature` per kept record, written beside the unit's shard
(:func:`write_signatures`, ``_units/NNNNN.near.parquet``), so a resumed run or the commit
never computes them again and a Ray worker's unit carries them. At the commit,
:class:`NearCommit` reads them for every unit and :func:`near_duplicates` runs once over the
rows exact de-duplication kept: the ``group`` of every row (the uid of its group's
representative, the first of the group in discovery order) and, in ``reject`` mode, the rows
to drop as ``near_duplicate`` with a detail naming the kept source and the similarity. Both
depend on the rows alone, never on the order units ran in.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..dataset.units import DoneMarker, sidecar_path
from ..dataset.write import write_parquet_atomic
from ..neardup import Signature, signature
from ..neargroups import find_groups
from ..record import MeshRecord
from .dedup import NEAR, KeptRow, source_label


@dataclasses.dataclass(slots=True)
class NearRow:
    """What the commit needs of one kept row: where it is, its order, its signature."""

    uid: str
    source: str
    root: int
    signature: Signature | None


def signature_rows(records: list[MeshRecord]) -> list[NearRow]:
    """One :class:`NearRow` per kept record of a unit."""
    return [NearRow(r.uid, r.source, r.root, signature(r.vertices, r.faces)) for r in records]


# ---------------------------------------------------------------------------- on disk


def signature_path(folder: str | Path, index: int) -> Path:
    """Where unit ``index``'s signatures are, in a dataset or staging folder."""
    return sidecar_path(folder, index, NEAR)


#: the schema metadata key that says which Signature fields are lists of arrays
_KINDS = b"bptdata.signature.lists"


def _column(values: list) -> tuple[pa.Array, pa.Array]:
    """One Signature field over the rows (an array, a list of arrays or None each) as two
    ``list<list<..>>`` columns: per row its arrays' values (flat, their own dtype) and their
    shapes; a row without a signature is null."""
    arrays = [a for v in values if v is not None for a in (v if isinstance(v, list) else [v])]
    dtype = arrays[0].dtype if arrays else np.dtype(np.int32)
    counts = [0 if v is None else len(v) if isinstance(v, list) else 1 for v in values]
    outer = pa.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32))
    mask = pa.array([v is None for v in values], pa.bool_())
    sizes = np.concatenate([[0], np.cumsum([a.size for a in arrays])]).astype(np.int32)
    flat = np.concatenate([a.ravel() for a in arrays]) if arrays else np.zeros(0, dtype)
    inner = pa.ListArray.from_arrays(pa.array(sizes), pa.array(flat.astype(dtype, copy=False)))
    dims = np.concatenate([[0], np.cumsum([a.ndim for a in arrays])]).astype(np.int32)
    shape = [d for a in arrays for d in a.shape]
    shapes = pa.ListArray.from_arrays(pa.array(dims), pa.array(shape, pa.int32()))
    return (
        pa.ListArray.from_arrays(outer, inner, mask=mask),
        pa.ListArray.from_arrays(outer, shapes, mask=mask),
    )


def _arrays(column: pa.ChunkedArray, shapes: pa.ChunkedArray) -> list[list[np.ndarray] | None]:
    """Inverse of :func:`_column`: per row its arrays (None: no signature)."""
    col, shp = column.combine_chunks(), shapes.combine_chunks()
    outer, valid = col.offsets.to_numpy(), col.is_valid().to_numpy(zero_copy_only=False)
    inner = col.values.offsets.to_numpy()
    flat = col.values.values.to_numpy(zero_copy_only=False).copy()  # writable, like np arrays
    dims, dim = shp.values.offsets.to_numpy(), shp.values.values.to_numpy().tolist()
    out = []
    for k in range(len(col)):
        ids = range(outer[k], outer[k + 1])
        out.append(
            [flat[inner[a] : inner[a + 1]].reshape(dim[dims[a] : dims[a + 1]]) for a in ids]
            if valid[k]
            else None
        )
    return out


def signatures_table(rows: list[NearRow]) -> pa.Table:
    """Rows as a table: ``uid``, ``source``, ``root``, ``signed``, then per field of
    :class:`~bptdata.neardup.Signature`, whatever fields it has, its arrays' values (typed,
    so sorted cells are delta-encoded) and ``FIELD.shape``."""
    cols = {
        "uid": pa.array([r.uid for r in rows], pa.string()),
        "source": pa.array([r.source for r in rows], pa.string()),
        "root": pa.array([r.root for r in rows], pa.int32()),
        "signed": pa.array([r.signature is not None for r in rows], pa.bool_()),
    }
    lists = []
    for f in dataclasses.fields(Signature):
        values = [None if r.signature is None else getattr(r.signature, f.name) for r in rows]
        if any(isinstance(v, list) for v in values):
            lists.append(f.name)
        cols[f.name], cols[f.name + ".shape"] = _column(values)
    return pa.table(cols).replace_schema_metadata({_KINDS: ",".join(lists).encode()})


def rows_from_table(table: pa.Table) -> list[NearRow]:
    """Inverse of :func:`signatures_table`."""
    lists = set((table.schema.metadata or {}).get(_KINDS, b"").decode().split(","))
    fields = {}
    for f in dataclasses.fields(Signature):
        got = _arrays(table.column(f.name), table.column(f.name + ".shape"))
        fields[f.name] = got if f.name in lists else [None if v is None else v[0] for v in got]
    d = table.select(["uid", "source", "root", "signed"]).to_pydict()
    out = []
    for k in range(table.num_rows):
        sig = Signature(**{n: v[k] for n, v in fields.items()}) if d["signed"][k] else None
        out.append(NearRow(d["uid"][k], d["source"][k], d["root"][k], sig))
    return out


def write_signatures(folder: str | Path, index: int, rows: list[NearRow]) -> None:
    """Write a unit's signatures atomically (before its done marker: the marker commits)."""
    path = signature_path(folder, index)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_parquet_atomic(signatures_table(rows), path, use_dictionary=False)


def read_signatures(folder: str | Path, index: int) -> list[NearRow]:
    return rows_from_table(pq.ParquetFile(signature_path(folder, index)).read())


def with_signatures(folder: str | Path, markers: dict[int, DoneMarker]) -> dict[int, DoneMarker]:
    """The done markers whose unit's signatures are in ``folder`` (the others run again)."""
    return {i: m for i, m in markers.items() if signature_path(folder, i).is_file()}


# ---------------------------------------------------------------------------- the decision


def near_duplicate_detail(label: str, similarity: float) -> str:
    """A near-duplicate reject's detail: the kept row's :func:`source_label`, the similarity."""
    return f"near-duplicate of {label} (kept), similarity {similarity:.3f}"


def near_duplicates(
    rows: list[NearRow], roots: int = 1, reject: bool = True
) -> tuple[list[str], dict[int, str]]:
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
    groups : list of str
        Per row, the uid of its group's representative (its own where it has no near-duplicate).
    drops : dict row -> detail
        The rows to reject as ``near_duplicate`` (empty unless ``reject``).
    """
    groups, matches = _search(rows, reject)
    drops = {
        i: near_duplicate_detail(_label(rows[j], roots), score) for i, (j, score) in matches.items()
    }
    return groups, drops


def _search(rows: list[NearRow], reject: bool) -> tuple[list[str], dict[int, tuple[int, float]]]:
    """Per row its group's uid; per dropped row the kept row it matched and the similarity."""
    keys = [(r.root, r.source) for r in rows]  # discovery order
    g = find_groups([r.signature for r in rows], keys, reject=reject)
    groups = [rows[int(g.group[i])].uid for i in range(len(rows))]
    matches = {i: (int(g.match[i]), float(g.score[i])) for i in range(len(rows)) if g.match[i] >= 0}
    return groups, matches


def _label(row: NearRow, roots: int) -> str:
    return source_label(row.source, row.root, roots)


class NearCommit:
    """The near-duplicate step of :func:`~bptdata.ingest.dedup.commit_units`.

    The commit asks :meth:`rows` for each unit's staged rows (read from its signatures, in
    ``out`` for a committed unit, else in the staging folder), walks them for exact copies,
    then gives :meth:`decide` the rows that are left.
    """

    def __init__(self, roots: int, reject: bool):
        self.roots, self.reject = roots, reject
        self._rows: dict[int, list[NearRow]] = {}

    def rows(self, folder: Path, index: int) -> list[KeptRow]:
        """Unit ``index``'s staged rows, as exact de-duplication walks them."""
        near = self._rows[index] = read_signatures(folder, index)
        return [KeptRow(r.uid, source_label(r.source, r.root, self.roots)) for r in near]

    def decide(self, kept: list[tuple[int, int]]) -> tuple[dict, dict, dict]:
        """``kept``: (unit, row) of every row exact de-duplication kept.

        Returns the group of each and the detail of each row to reject as ``near_duplicate``,
        by (unit, row); and for each such row's uid, how an exact copy's ``duplicate`` detail
        names it (``a.obj, a near-duplicate of b.obj``: the row kept is b.obj).
        """
        rows, n = [self._rows[i][j] for i, j in kept], self.roots
        groups, matches = _search(rows, self.reject)
        drops, labels = {}, {}
        for k, (j, score) in matches.items():
            drops[kept[k]] = near_duplicate_detail(_label(rows[j], n), score)
            labels[rows[k].uid] = f"{_label(rows[k], n)}, a near-duplicate of {_label(rows[j], n)}"
        return dict(zip(kept, groups)), drops, labels
