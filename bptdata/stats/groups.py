"""Near-duplicate groups in a dataset: how many, the largest, and a sheet of their thumbnails.

A meshes or training dataset with a ``group`` column (the uid of each row's near-duplicate
representative, :mod:`bptdata.neargroups`) is summarized by :func:`group_summary`; the terminal
prints :func:`describe_groups` and the report embeds :func:`group_sheet`, one row of
thumbnails per group, side by side.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from ..split import VAL_FRACTION, is_val, split_key
from .render import render_mesh


def group_summary(groups: list[str | None], largest: int = 5) -> dict:
    """Counts over a ``group`` column (None: a row without a group counts as its own).

    Returns
    -------
    dict: ``rows``, ``groups`` (distinct groups, singletons included), ``grouped_rows``
    (rows in groups of two or more), ``largest`` (``[(group, size), ...]``, biggest first,
    ties by group).
    """
    sizes = Counter(g for g in groups if g is not None)
    alone = sum(g is None for g in groups)
    big = sorted(((g, n) for g, n in sizes.items() if n > 1), key=lambda e: (-e[1], e[0]))
    return {
        "rows": len(groups),
        "groups": len(sizes) + alone,
        "grouped_rows": sum(n for _, n in big),
        "largest": big[:largest],
    }


def describe_groups(summary: dict) -> str:
    """The terminal's lines for :func:`group_summary` (and :func:`dataset_groups`)."""
    rejected = summary.get("rejected")
    lines = [
        f"near-duplicate groups: {summary['groups']} for {summary['rows']} rows "
        f"({summary['grouped_rows']} rows in groups of 2+"
        + (f", {rejected} of them rejected as near_duplicate)" if rejected else ")")
    ]
    for g, n in summary["largest"]:
        lines.append(f"  {n:5d} rows  group {g}")
    split = summary.get("split")
    if split:
        t, v = split["train"], split["val"]
        lines.append(
            f"split by group (val_fraction {split['fraction']:g}, bptdata train's default): "
            f"train {t['rows']} rows in {t['groups']} groups, val {v['rows']} rows in "
            f"{v['groups']} groups"
        )
    return "\n".join(lines)


def group_sheet(
    members: dict[str, list[tuple[np.ndarray, np.ndarray]]],
    path: str | Path,
    per_group: int = 5,
    size: int = 128,
) -> Path:
    """A PNG with one row per group of its members' thumbnails, side by side.

    Parameters
    ----------
    members : dict group -> list of (vertices (V, 3), faces (F, 3))
        The meshes to draw, in the order given (the representative first).
    path : where the PNG goes.
    per_group : at most this many thumbnails per row.
    size : pixels per thumbnail.
    """
    from PIL import Image

    rows = list(members.values())
    width = max((min(len(r), per_group) for r in rows), default=1)
    sheet = Image.new("RGB", (size * width, size * max(len(rows), 1)), (255, 255, 255))
    for y, meshes in enumerate(rows):
        for x, (v, f) in enumerate(meshes[:per_group]):
            sheet.paste(render_mesh(v, f, size), (x * size, y * size))
    path = Path(path)
    sheet.save(path, format="PNG", optimize=True)
    return path


def dataset_groups(
    shards: list[Path], rejects: Path | None = None, fraction: float = VAL_FRACTION
) -> dict | None:
    """The near-duplicate groups of a dataset and its validation split; None without groups.

    Reads the shards' ``uid`` and ``group`` columns and the ``near_duplicate`` rejects (whose
    metrics name their group): a group's members are its kept rows and its rejected
    near-duplicates. Memory grows with the rows in groups of two or more, not with the rows.

    Returns
    -------
    dict: :func:`group_summary`'s keys over the members, ``rejected`` (near-duplicates among
    them), and ``split`` (:func:`bptdata.split.split_sizes` over the kept rows).
    """
    import json

    import pyarrow.parquet as pq

    grouped = [p for p in shards if "group" in pq.read_schema(p).names]
    if not grouped:
        return None
    split = {"train": {"rows": 0, "groups": 0}, "val": {"rows": 0, "groups": 0}}
    others: Counter = Counter()  # group -> members that are not its representative
    alone = Counter()  # split -> rows that are their group's representative
    for p in grouped:
        t = pq.ParquetFile(p).read(columns=["uid", "group"]).to_pydict()
        for uid, g in zip(t["uid"], t["group"]):
            key = split_key({"uid": uid, "group": g})
            s = "val" if is_val(key, fraction) else "train"
            split[s]["rows"] += 1
            if key == uid:
                alone[s] += 1
            else:
                others[key] += 1
    rejected: Counter = Counter()
    if rejects is not None and rejects.exists():
        t = pq.ParquetFile(rejects).read(columns=["reason", "metrics"]).to_pydict()
        for reason, m in zip(t["reason"], t["metrics"]):
            if reason == "near_duplicate":
                g = json.loads(m or "{}").get("group")
                rejected[g] += g is not None
    wanted = set(others) | set(rejected)
    present = set()  # representatives among the kept rows, of groups with other members
    for p in grouped if wanted else []:
        uids = pq.ParquetFile(p).read(columns=["uid"]).column(0).to_pylist()
        present.update(u for u in uids if u in wanted)
    for g in others:  # a group whose representative is not a row (a training dataset's
        if g not in present:  # too_long reject) is still one group
            split["val" if is_val(g, fraction) else "train"]["groups"] += 1
    for s in split:
        split[s]["groups"] += alone[s]
    members = [g for g, n in (others + rejected).items() for _ in range(n)] + sorted(present)
    summary = group_summary(members)
    singles = sum(alone.values()) - len(present)
    summary["rows"] += singles
    summary["groups"] += singles
    summary["rejected"] = sum(rejected.values())
    summary["split"] = {"fraction": fraction, **split}
    return summary


def group_members(
    dataset: str | Path, groups: list[str], per_group: int = 5
) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """The meshes of ``groups``' members, for :func:`group_sheet`: the representative first,
    then the group's other kept rows, then its rejected near-duplicates (re-loaded from their
    files, :func:`~bptdata.stats.lookup.find_reject_geometry`), at most ``per_group`` each."""
    import json

    import pyarrow.parquet as pq

    from ..dataset import load_manifest, rejects_path, shard_paths
    from .lookup import find_reject_geometry, read_row

    wanted = set(groups)
    found: dict[str, list] = {g: [] for g in groups}
    for shard in shard_paths(dataset):
        if "group" not in pq.read_schema(shard).names:
            continue
        t = pq.ParquetFile(shard).read(columns=["uid", "group"]).to_pydict()
        for k, (uid, g) in enumerate(zip(t["uid"], t["group"])):
            if g in wanted:
                found[g].append((uid != g, shard, k))
    out: dict[str, list] = {}
    for g in groups:
        rows = sorted(found[g], key=lambda e: e[0])[:per_group]
        out[g] = [tuple(read_row(s, k, ["vertices", "faces"]).values()) for _, s, k in rows]
    rej = rejects_path(dataset, load_manifest(dataset))
    if rej.exists():
        t = pq.ParquetFile(rej).read(columns=["source", "root", "stage", "metrics"]).to_pydict()
        for src, root, stage, m in zip(t["source"], t["root"], t["stage"], t["metrics"]):
            g = json.loads(m or "{}").get("group") if stage == "neardup" else None
            if g in wanted and len(out[g]) < per_group:
                v, f = find_reject_geometry(dataset, src, stage, root)
                if v is not None:
                    out[g].append((v, f))
    return out
