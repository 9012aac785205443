"""A curator's decisions (``bptdata review``) as rows of scripts/fit_quality.py's data.

Each decided file is found through the dataset (by its sha256), measured as the corpus files
are, labelled 1 (keep) or 0 (reject) and grouped by its folder (``review:<folder>``: a folder's
files are held out together); together they take ``share`` of the total weight.
"""

from __future__ import annotations

import hashlib
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from bptdata.io.load import load_mesh


def decided_rows(decisions: Path, dataset: Path) -> list[dict]:
    """The decided files' rows (metrics and ``label``, ``group``, ``kind="review"``, ...)."""
    from quality_data import measured

    from bptdata.review import ReviewIndex, read_decisions

    index = ReviewIndex(dataset)
    by_sha = {sha: i for i, sha in enumerate(index.sha256) if sha}
    rows = []
    for sha, (decision, _) in sorted(read_decisions(decisions).items()):
        i = by_sha.get(sha)
        where = index.input_path(i) if i is not None else None
        if where is None:
            print(f"  {sha[:12]}: not in {dataset}; left out", file=sys.stderr)
            continue
        path = Path(where[0])
        if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != sha:
            print(f"  {path}: gone or changed since it was decided; left out", file=sys.stderr)
            continue
        raw = load_mesh(path)
        m = measured(raw.vertices, raw.faces)
        if m is not None:
            folder = str(Path(index.source[i]).parent)
            rows.append(
                {
                    **m,
                    "label": int(decision == "keep"),
                    "group": f"review:{folder}",
                    "kind": "review",
                    "tool": "",
                    "target": -1,
                    "id": index.source[i],
                    "src": index.source[i],
                }
            )
    return rows


def with_decisions(weights, share: float):
    """``weights`` for the corpus rows, scaled to 1 - ``share``; the decided rows split ``share``
    of the total weight equally."""

    def weigh(rows) -> np.ndarray:
        mine = np.array([r["kind"] == "review" for r in rows])
        w = np.zeros(len(rows))
        if (~mine).any():
            w[~mine] = weights([r for r, m in zip(rows, mine) if not m]) / (~mine).sum()
            w[~mine] *= 1 - share if mine.any() else 1.0
        if mine.any():
            w[mine] = share / mine.sum()
        return w * len(rows)

    return weigh


def decided_table(rows, shipped, held_out, cut) -> None:
    """Per folder of decided meshes: the share on the curator's side of ``cut``."""
    by = defaultdict(list)
    for i, r in enumerate(rows):
        by[(r["label"], r["group"])].append(i)
    lab = np.array([r["label"] for r in rows]) == 1

    def right(s, ix):
        return float(np.mean(np.where(lab[ix], s[ix] >= cut, s[ix] < cut)))

    print(f"\ndecided meshes: share on the curator's side of {cut} (keep: >=, reject: <)")
    print(f"{'folder':44s} {'n':>4s} {'shipped':>8s} {'held out':>9s}")
    for (label, g), ix in sorted(by.items()):
        name = ("keep   " if label else "reject ") + g
        print(f"{name[:44]:44s} {len(ix):4d} {right(shipped, ix):8.1%} {right(held_out, ix):9.1%}")
    ix = np.arange(len(rows))
    print(f"{'all decided':44s} {len(ix):4d} {right(shipped, ix):8.1%} {right(held_out, ix):9.1%}")
