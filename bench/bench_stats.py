"""Peak memory and speed of ``compute_stats`` over generated datasets of 5k and 10k rows.

Run: ``.venv/bin/python bench/bench_stats.py [--rows 5000 10000] [--no-compare]``

Writes meshes datasets of generated grid meshes (2 to 288 faces, random placement) through
:mod:`bptdata.dataset`, then measures each in a fresh process (peak RSS from ``getrusage``), side
by side in one run. A memory-bounded stats pass shows the same peak for every size.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from bptdata.dataset.folder import finalize
from bptdata.dataset.units import UnitResult, write_unit
from bptdata.schema import MESH_FIELDS, TRIPLE_I16, TRIPLE_I32, triples_column

MEASURE = textwrap.dedent(
    """
    import json, resource, sys, time
    from bptdata.stats import compute_stats
    t = time.perf_counter()
    s = compute_stats(sys.argv[1], compare=sys.argv[2] == "1")
    print(json.dumps({"rows": s["counts"]["rows_read"], "faces": s["totals"]["faces"],
                      "seconds": time.perf_counter() - t,
                      "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
    """
)


def grid(nx: int, ny: int, scale: int, origin: np.ndarray):
    xs, ys = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), indexing="ij")
    v = np.stack([xs.ravel() * scale, ys.ravel() * scale, np.zeros(xs.size, int)], 1) + origin
    idx = np.arange(len(v)).reshape(nx + 1, ny + 1)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
        idx[:-1, 1:].ravel(),
    )
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v.astype(np.int16), f.astype(np.int32)


def write(out: Path, rows: int, unit_rows: int = 1000, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for u, start in enumerate(range(0, rows, unit_rows)):
        n = min(unit_rows, rows - start)
        verts, faces = [], []
        for _ in range(n):
            nx, ny = rng.integers(1, 13, size=2)
            scale = int(rng.integers(1, 5))
            origin = rng.integers(0, 127 - 12 * scale, size=3)
            v, f = grid(int(nx), int(ny), scale, origin)
            verts.append(v)
            faces.append(f)
        table = pa.table(
            {
                "uid": pa.array([f"u{start + i:07d}" for i in range(n)]),
                "source": pa.array([f"gen/{start + i:07d}.obj" for i in range(n)]),
                "root": pa.array([0] * n, pa.int32()),
                "vertices": triples_column(verts, TRIPLE_I16),
                "faces": triples_column(faces, TRIPLE_I32),
                "num_vertices": pa.array([len(v) for v in verts], pa.int32()),
                "num_faces": pa.array([len(f) for f in faces], pa.int32()),
            },
            schema=pa.schema(MESH_FIELDS),
        )
        write_unit(out, u, UnitResult(table, [], discovered=n))
    finalize(out, {"kind": "meshes", "stage": "bench"}, -(-rows // unit_rows))


def measure(path: Path, compare: bool) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", MEASURE, str(path), "1" if compare else "0"],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, nargs="+", default=[5000, 10000])
    ap.add_argument("--no-compare", action="store_true", help="skip the tokenizer comparison")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        print(f"{'rows':>8} {'faces':>10} {'seconds':>9} {'rows/s':>8} {'peak RSS MiB':>13}")
        for rows in args.rows:
            path = Path(tmp) / f"ds{rows}"
            t = time.perf_counter()
            write(path, rows)
            wrote = time.perf_counter() - t
            r = measure(path, not args.no_compare)
            print(
                f"{r['rows']:>8} {r['faces']:>10,} {r['seconds']:>9.1f} "
                f"{r['rows'] / r['seconds']:>8.0f} {r['rss_mib']:>13.1f}"
                f"   (dataset written in {wrote:.1f} s)"
            )


if __name__ == "__main__":
    main()
