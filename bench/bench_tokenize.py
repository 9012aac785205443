"""Benchmark of ``bptdata tokenize``: meshes/s with 50k points, and peak memory vs dataset size.

Builds meshes datasets of N and 2N meshes (the artist corpus in ../shared, repeated as needed,
or synthetic primitives when it is absent), then tokenizes each in a fresh subprocess and reads
its peak resident memory (``ru_maxrss``). Memory is bounded by one unit (``--shard-rows`` rows
of 50k points), so it stays flat when the dataset doubles. Also prints the error the float16
point and normal columns add.

Usage::

    .venv/bin/python bench/bench_tokenize.py [--meshes 256] [--points 50000] [--shard-rows 128]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.mesh_fixtures import synthetic_meshes, write_meshes_dataset  # noqa: E402

CORPUS = ROOT.parent / "shared" / "corpus"

CHILD = r"""
import json, resource, sys, time
from bptdata.tokenize import tokenize_dataset
meshes, out, points, shard_rows, workers = sys.argv[1:6]
t = time.perf_counter()
m = tokenize_dataset(meshes, out, max_len=0, num_points=int(points),
                     shard_rows=int(shard_rows), workers=int(workers))
dt = time.perf_counter() - t
self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
kids_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({"seconds": dt, "kept": m["counts"]["kept"], "self_mb": self_kb / 1024,
                  "workers_mb": kids_kb / 1024, "timings": m["timings"]}))
"""


BASELINE = r"""
import resource
import bptdata.tokenize
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def corpus_items(n: int):
    """``n`` (source, quantized mesh) pairs: the artist corpus repeated, or synthetic meshes."""
    from bptdata.io.load import load_mesh
    from bptdata.quantize import preprocess

    files = sorted((CORPUS / "artist").rglob("*.glb")) if CORPUS.is_dir() else []
    if not files:
        return synthetic_meshes(n), "synthetic primitives"
    base = []
    for p in files:
        raw = load_mesh(p)
        base.append((str(p.relative_to(CORPUS)), preprocess(raw.vertices, raw.faces)))
    items = [(f"{s}#{i // len(base)}", q) for i, (s, q) in enumerate(base * (n // len(base) + 1))]
    return items[:n], f"../shared/corpus/artist ({len(base)} files, repeated)"


def run_child(meshes: Path, out: Path, points: int, shard_rows: int, workers: int) -> dict:
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            CHILD,
            str(meshes),
            str(out),
            str(points),
            str(shard_rows),
            str(workers),
        ],
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    return json.loads(r.stdout.strip().splitlines()[-1])


def split_encode_sample(items, points: int) -> tuple[float, float]:
    """Mean milliseconds per mesh of BPT encoding and of point sampling, timed apart."""
    from bptdata.codec import encode
    from bptdata.points import sample_surface

    t = time.perf_counter()
    for _, q in items:
        encode(q.vertices, q.faces)
    enc = time.perf_counter() - t
    t = time.perf_counter()
    for i, (_, q) in enumerate(items):
        sample_surface(q.vertices, q.faces, points, i)
    smp = time.perf_counter() - t
    return enc * 1e3 / len(items), smp * 1e3 / len(items)


def float16_error(train: Path) -> tuple[float, float]:
    """Max abs error of float16 points and max angle (degrees) of float16 normals."""
    from bptdata.dataset import iter_records
    from bptdata.points import sample_surface, uid_seed

    worst_p, worst_deg = 0.0, 0.0
    for rec in iter_records(train, columns=["uid", "vertices", "faces", "points", "normals"]):
        p, n, _ = sample_surface(
            rec["vertices"], rec["faces"], len(rec["points"]), uid_seed(rec["uid"])
        )
        worst_p = max(worst_p, float(np.abs(rec["points"] - p).max()))
        s = rec["normals"].astype(np.float64)
        cos = np.einsum("ij,ij->i", s / np.linalg.norm(s, axis=1, keepdims=True), n)
        worst_deg = max(worst_deg, float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max()))
    return worst_p, worst_deg


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=int, default=256, help="N (the second run has 2N)")
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--shard-rows", type=int, default=128)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-tokenize-") as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        items, what = corpus_items(2 * args.meshes)
        faces = [len(q.faces) for _, q in items]
        small = write_meshes_dataset(tmp / "m1", items[: args.meshes], shard_rows=64)
        big = write_meshes_dataset(tmp / "m2", items, shard_rows=64)
        print(f"input: {what}; built in {time.perf_counter() - t:.1f} s")
        print(f"faces per mesh: mean {np.mean(faces):.0f}, max {max(faces)}")
        print(f"points per mesh: {args.points}, shard rows: {args.shard_rows}\n")
        print(
            f"{'meshes':>7} {'workers':>7} {'seconds':>8} {'meshes/s':>9} {'peak MB':>8}"
            f" {'MB/mesh on disk':>16}"
        )
        results = {}
        for name, src, n, workers in (
            ("N", small, args.meshes, 1),
            ("2N", big, 2 * args.meshes, 1),
            ("2N", big, 2 * args.meshes, 2),
        ):
            out = tmp / f"t-{name}-{workers}"
            r = run_child(src, out, args.points, args.shard_rows, workers)
            assert r["kept"] == n, r
            peak = r["self_mb"] if workers == 1 else max(r["self_mb"], r["workers_mb"])
            disk = sum(p.stat().st_size for p in out.glob("data/shard-*.parquet")) / 2**20 / n
            print(
                f"{n:>7} {workers:>7} {r['seconds']:>8.1f} {n / r['seconds']:>9.1f}"
                f" {peak:>8.0f} {disk:>16.2f}"
            )
            results[(name, workers)] = (r, out)
        base = subprocess.run(
            [sys.executable, "-c", BASELINE], check=True, capture_output=True, text=True
        )
        print(
            f"(a process that only imports bptdata.tokenize peaks at {float(base.stdout):.0f} MB)"
        )
        r1, out1 = results[("N", 1)]
        r2, _ = results[("2N", 1)]
        print(f"\npeak memory 2N / N (1 worker): {r2['self_mb'] / r1['self_mb']:.2f}")
        t2 = r2["timings"]["cpu_s"]
        per = 1e3 / (2 * args.meshes)
        print(
            f"CPU ms per mesh (2N, 1 worker): read {t2['read'] * per:.1f}, encode + sample "
            f"{t2['encode_sample'] * per:.1f}, build table + write shard {t2['write'] * per:.1f}"
        )
        enc, smp = split_encode_sample(items[: args.meshes], args.points)
        print(f"  in-process, ms per mesh: encode {enc:.1f}, sample {args.points} points {smp:.1f}")
        ep, ed = float16_error(out1)
        print(
            f"float16 error over {args.meshes} meshes: points max abs {ep:.2e}"
            f" (bound 2**-12 = {2**-12:.2e}), normals max angle {ed:.3f} deg"
        )


if __name__ == "__main__":
    main()
