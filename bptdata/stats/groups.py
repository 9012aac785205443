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
    """The terminal's lines for :func:`group_summary`."""
    lines = [
        f"near-duplicate groups: {summary['groups']} for {summary['rows']} rows "
        f"({summary['grouped_rows']} rows in groups of 2+)"
    ]
    for g, n in summary["largest"]:
        lines.append(f"  {n:5d} rows  group {g}")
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
