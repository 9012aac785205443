"""Benchmark of the BPT codec: microseconds per face for preprocessing, encode and decode.

Loads every artist file of ../shared/corpus once (outside the timing), groups them by face count
(<1k, 1-4k, 4-10k, >10k), and times ``preprocess`` and ``encode`` (C fast path and the Python
reference, side by side in one run) and ``decode`` separately, best of a few repeats per file.
A group's figure is its total time over its total faces (input faces for preprocessing,
quantized faces for the codec). Then the same on a generated mesh of about 100k faces. Prints a
markdown table (docs/performance.md). Corpus groups are skipped with a message when ../shared is absent.

Usage::

    .venv/bin/python bench/bench_codec.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from bptdata.codec import HAVE_C, decode, encode
from bptdata.io.load import LoadError, load_mesh
from bptdata.quantize import preprocess

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "corpus"
GROUPS = [
    ("<1k", 0, 1_000),
    ("1-4k", 1_000, 4_000),
    ("4-10k", 4_000, 10_000),
    (">10k", 10_000, None),
]


def best_of(fn, repeats: int) -> tuple[float, object]:
    """Smallest wall time of ``repeats`` calls of ``fn`` (seconds) and its last result."""
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def layered_terrain(layers: int = 4, n: int = 113, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``layers`` stacked wavy n x n height fields with random quad diagonals.

    With n = 113 the grid step is just over one 7-bit cell, so no face collapses under
    quantization: 4 x 2 x 112^2 = 100,352 faces with the valence-6 patch structure of a
    regular artist surface.

    Returns
    -------
    vertices : (layers * n * n, 3) float
    faces : (layers * 2 * (n - 1)^2, 3) int64
    """
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).reshape(-1)
    a, b, c, d = i, i + 1, i + n, i + n + 1
    verts, faces = [], []
    for k in range(layers):
        z = -0.6 + 0.4 * k + 0.05 * np.sin(3 * x + k) * np.cos(2 * y)
        verts.append(np.stack([x, y, z], axis=-1).reshape(-1, 3))
        flip = rng.random(len(i)) < 0.5
        f1 = np.where(flip[:, None], np.stack([a, c, d], 1), np.stack([a, c, b], 1))
        f2 = np.where(flip[:, None], np.stack([a, d, b], 1), np.stack([b, c, d], 1))
        faces.append(np.concatenate([f1, f2]) + k * n * n)
    return np.concatenate(verts), np.concatenate(faces)


def measure(v, f, repeats: int) -> dict:
    """Best-of timings (seconds) of one mesh's preprocessing, encode (C, Python) and decode."""
    tp, q = best_of(lambda: preprocess(v, f), repeats)
    r = {"in_faces": len(f), "faces": len(q.faces), "pre": tp, "c": np.nan, "py": np.nan}
    if len(q.faces) == 0:
        r["dec"] = 0.0
        return r
    if HAVE_C:
        r["c"], tokens = best_of(lambda: encode(q.vertices, q.faces, impl="c"), repeats)
    r["py"], tokens = best_of(
        lambda: encode(q.vertices, q.faces, impl="python"), max(1, repeats // 2)
    )
    r["dec"], _ = best_of(lambda: decode(tokens), repeats)
    return r


def corpus_files() -> list[Path]:
    with open(CORPUS / "labels.csv", newline="") as fh:
        return [CORPUS / row["path"] for row in csv.DictReader(fh) if row["kind"] == "artist"]


def row(name: str, files: int, rs: list[dict]) -> str:
    inf = sum(r["in_faces"] for r in rs)
    nf = sum(r["faces"] for r in rs)

    def us(key, denom):
        total = sum(r[key] for r in rs)
        return "-" if np.isnan(total) or denom == 0 else f"{total / denom * 1e6:.2f}"

    cells = [
        name,
        str(files),
        f"{inf:,}",
        us("pre", inf),
        us("c", nf),
        us("py", nf),
        us("dec", nf),
    ]
    return "| " + " | ".join(cells) + " |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="best of this many runs per file")
    args = ap.parse_args(argv)
    print(f"C fast path: {'built' if HAVE_C else 'NOT built (Python only)'}", file=sys.stderr)
    lines = [
        "| meshes | files | faces | preprocess us/face | encode C us/face "
        "| encode Python us/face | decode us/face |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    if (CORPUS / "labels.csv").exists():
        by_group: dict[str, list[dict]] = {g[0]: [] for g in GROUPS}
        for path in corpus_files():
            try:
                raw = load_mesh(path)
            except LoadError as exc:
                print(f"skipped: {exc}", file=sys.stderr)
                continue
            n = len(raw.faces)
            name = next(g for g, lo, hi in GROUPS if n >= lo and (hi is None or n < hi))
            by_group[name].append(measure(raw.vertices, raw.faces, args.repeats))
        for name, _, _ in GROUPS:
            rs = by_group[name]
            lines.append(row(f"corpus {name} faces", len(rs), rs) if rs else f"| {name} | 0 |")
        everything = [r for rs in by_group.values() for r in rs]
        lines.append(row("corpus, all artist files", len(everything), everything))
    else:
        print(f"{CORPUS} is absent: corpus groups skipped", file=sys.stderr)
    v, f = layered_terrain()
    r = measure(v, f, max(1, args.repeats // 2))
    lines.append(row(f"generated terrain ({r['faces']:,} faces kept)", 1, [r]))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
