"""A stage's units on disk: each unit's shard, rejects and done marker, written atomically
(:func:`write_unit`), found again on resume (:func:`done_units`), and their CPU seconds summed."""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from ..record import Reject
from .layout import DATA_DIR, ROW_GROUP_ROWS, UNITS_DIR, shard_name
from .read import file_digest
from .write import jsonable, write_json_atomic, write_parquet_atomic


@dataclass
class Unit:
    """A numbered slice of a stage's input: ``items`` are what its unit function reads (ingest:
    :class:`~bptdata.ingest.discover.Entry`; tokenize: global input row numbers)."""

    index: int
    items: list


@dataclass
class UnitResult:
    """What one unit produced: kept rows as a table, its rejects, and CPU seconds per step."""

    table: pa.Table | None
    rejects: list[Reject] = field(default_factory=list)
    cpu_s: dict[str, float] = field(default_factory=dict)
    discovered: int = 0


@dataclass
class DoneMarker:
    """A finished unit, as ``_units/NNNNN.json`` records it: what the manifest sums.

    ``shard`` is ``{"path", "rows", "sha256"}`` (None when the unit kept nothing); ``cpu_s`` the
    unit's CPU seconds per step (additive; not in the manifest, whose bytes never vary).
    """

    unit: int
    discovered: int
    kept: int
    shard: dict | None
    rejects: list[Reject]
    cpu_s: dict[str, float] = field(default_factory=dict)

    @property
    def reasons(self) -> dict[str, int]:
        return dict(sorted(Counter(r.reason for r in self.rejects).items()))

    def to_json(self) -> dict:
        rejects = [r.as_row() for r in self.rejects]
        return jsonable(
            {
                "unit": self.unit,
                "discovered": self.discovered,
                "kept": self.kept,
                "rejected": len(rejects),
                "reasons": self.reasons,
                "shard": self.shard,
                "cpu_s": self.cpu_s,
                "rejects": rejects,
            }
        )

    @classmethod
    def from_json(cls, d: dict) -> DoneMarker:
        rejects = []
        for r in d["rejects"]:
            m = r.get("metrics") or {}
            m = json.loads(m) if isinstance(m, str) else m  # (0.1 stored the JSON text)
            rejects.append(
                Reject(
                    r["source"], r["stage"], r["reason"], r.get("detail", ""), m, r.get("root", 0)
                )
            )
        return cls(
            int(d["unit"]),
            int(d["discovered"]),
            int(d["kept"]),
            d.get("shard"),
            rejects,
            dict(d.get("cpu_s", d.get("counters", {}))),
        )


def marker_path(out: str | os.PathLike, index: int) -> Path:
    return Path(out) / UNITS_DIR / f"{index:05d}.json"


def sidecar_path(out: str | os.PathLike, index: int, kind: str) -> Path:
    """A file a stage keeps beside unit ``index``'s done marker, written before it (ingest's
    ``near``: its rows' near-duplicate signatures)."""
    return Path(out) / UNITS_DIR / f"{index:05d}.{kind}.parquet"


def write_unit(
    out: str | os.PathLike,
    index: int,
    result: UnitResult,
    row_group_size: int = ROW_GROUP_ROWS,
    use_dictionary: bool | list[str] = False,
    timer: str | None = None,
) -> DoneMarker:
    """Write one unit's shard atomically, then its done marker (with the rejects); return it.

    ``timer``: a step name under which the CPU seconds of this write are added to the
    marker's ``cpu_s``.
    """
    start = time.process_time()
    out = Path(out)
    (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    shard = None
    rows = 0
    if result.table is not None and result.table.num_rows:
        rows = result.table.num_rows
        (out / DATA_DIR).mkdir(exist_ok=True)
        name = shard_name(index)
        digest = write_parquet_atomic(result.table, out / name, row_group_size, use_dictionary)
        shard = {"path": name, "rows": rows, "sha256": digest}
    marker = DoneMarker(index, result.discovered, rows, shard, list(result.rejects))
    marker.cpu_s = dict(result.cpu_s)
    if timer:
        marker.cpu_s[timer] = marker.cpu_s.get(timer, 0.0) + time.process_time() - start
    write_json_atomic(marker.to_json(), marker_path(out, index))
    return marker


def write_marker(out: str | os.PathLike, marker: DoneMarker) -> None:
    """Write a unit's done marker (as :func:`write_unit` does) for a shard already in place."""
    (Path(out) / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    write_json_atomic(marker.to_json(), marker_path(out, marker.unit))


def done_units(out: str | os.PathLike) -> dict[int, DoneMarker]:
    """Done markers of the units a previous run finished, by unit index.

    A unit whose shard is missing or no longer has the sha256 its marker records (truncated,
    a flipped byte) is left out, so a re-run redoes it: that is how the stage that made a
    damaged dataset repairs it.
    """
    d = Path(out) / UNITS_DIR
    found = {}
    if d.is_dir():
        for p in sorted(d.glob("[0-9]*.json")):
            try:
                m = DoneMarker.from_json(json.loads(p.read_text()))
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                continue  # a torn or foreign marker: the unit runs again
            if _intact(out, m):
                found[m.unit] = m
    return found


def _intact(out: str | os.PathLike, marker: DoneMarker) -> bool:
    """Whether a done unit's shard (if it wrote one) is on disk with its recorded sha256."""
    if not marker.shard:
        return True
    digest = file_digest(Path(out) / marker.shard["path"])
    return digest is not None and digest == marker.shard.get("sha256")


def summed_cpu(markers: dict[int, DoneMarker]) -> dict[str, float]:
    """CPU seconds per step, summed over the units."""
    total: Counter = Counter()
    for m in markers.values():
        total.update({k: v for k, v in m.cpu_s.items() if isinstance(v, (int, float))})
    return dict(total)
