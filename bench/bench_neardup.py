"""Near-duplicate search over many signatures: LSH candidates, the exact check, the groups.

The signatures are synthetic (making 100,000 real ones would time the sampling, not the
search): distinct meshes get random sketches and random cells; a planted near-duplicate
copies a base's sketch with ``--noise`` of its hashes redrawn (the sketches of real copies
agree in 70-100% of their hashes) and its cells with a few moved by one step. Random
sketches of distinct meshes collide less than real ones do, so this times the search and the
checks the planted pairs need; scripts/eval_neardup.py gives the candidate rate on real meshes.

With ``--corpus DIR``: the CPU per file of today's ingest step (process_file: load, quantize,
measure, filter) and of the near-duplicate signature on the same record, file after file in
one run, and the search over the kept rows, per file.

Use: python bench/bench_neardup.py --n 100000
     python bench/bench_neardup.py --corpus ../shared/corpus
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from bptdata.neardup import HASHES, VOXELS, Signature
from bptdata.neargroups import find_groups


def synthetic(n: int, planted: float, noise: float, seed: int = 0):
    """``n`` signatures, ``planted`` of them copies of an earlier one; (signatures, base)
    where ``base[i]`` is the mesh a copy was made from (-1 for distinct meshes)."""
    rng = np.random.default_rng(seed)
    sigs, base = [], np.full(n, -1)
    for i in range(n):
        if i > 0 and rng.random() < planted:
            j = int(rng.integers(i))
            while base[j] >= 0:
                j = int(base[j])
            sk = sigs[j].sketches[0].copy()
            redraw = rng.random(HASHES) < noise
            sk[0, redraw] = rng.integers(0, 2**32, redraw.sum(), dtype=np.uint32)
            cells = sigs[j].voxels[0].astype(np.int64)
            moved = rng.random(len(cells)) < 0.05
            cells[moved] = np.clip(
                cells[moved] + rng.choice([-1, 1], moved.sum()), 0, VOXELS**3 - 1
            )
            sigs.append(Signature([np.unique(cells).astype(np.uint16)], [sk], sigs[j].aspect))
            base[i] = j
        else:
            k = int(rng.integers(200, 1200))
            cells = np.unique(rng.integers(0, VOXELS**3, k)).astype(np.uint16)
            sk = rng.integers(0, 2**32, (1, HASHES), dtype=np.uint32)
            sigs.append(Signature([cells], [sk], rng.uniform(0.2, 1, (1, 3)).astype(np.float32)))
    return sigs, base


def corpus_overhead(root: Path) -> None:
    """Print ingest's per-file CPU beside the near-duplicate step's, measured file by file."""
    from bptdata.ingest.config import load_pipeline
    from bptdata.ingest.neardup import near_duplicates, signature_rows
    from bptdata.ingest.process import process_file
    from bptdata.record import MeshRecord

    cfg = load_pipeline("default")
    files = sorted(
        p for p in root.rglob("*") if p.suffix.lower() in (".glb", ".obj", ".ply", ".stl", ".off")
    )
    base = sig = 0.0
    rows = []
    for p in files:
        t0 = time.process_time()
        rec = process_file(str(p), cfg, str(root))
        t1 = time.process_time()
        if isinstance(rec, MeshRecord):
            rec.source = str(p.relative_to(root))
            rows += signature_rows([rec])
        t2 = time.process_time()
        base, sig = base + t1 - t0, sig + t2 - t1
    t0 = time.process_time()
    near_duplicates(rows)
    search = time.process_time() - t0
    n = len(files)
    print(f"ingest CPU per file, {n} files of {root} ({len(rows)} kept), side by side:")
    print(f"  process_file (load, quantize, measure, filter): {base / n * 1e3:.2f} ms")
    print(f"  near-duplicate signature: {sig / n * 1e3:.2f} ms; search: {search / n * 1e3:.2f} ms")
    print(f"  overhead: {(sig + search) / base:.1%} of process_file")
    sizes = [
        sum(x.nbytes for x in r.signature.voxels + r.signature.sketches) + r.signature.aspect.nbytes
        for r in rows
        if r.signature is not None
    ]
    print(
        f"  signature size: {np.mean(sizes) / 1e3:.1f} KB a kept file ({max(sizes) / 1e3:.0f} KB most)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--planted", type=float, default=0.1, help="share of copies")
    ap.add_argument("--noise", type=float, default=0.15, help="share of a copy's hashes redrawn")
    ap.add_argument("--corpus", type=Path, default=None, help="measure ingest overhead instead")
    args = ap.parse_args()
    if args.corpus:
        return corpus_overhead(args.corpus)
    t0 = time.perf_counter()
    sigs, base = synthetic(args.n, args.planted, args.noise)
    made = time.perf_counter() - t0
    keys = [f"{i:08d}" for i in range(args.n)]
    wall, cpu = time.perf_counter(), time.process_time()
    g = find_groups(sigs, keys)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    copies = np.nonzero(base >= 0)[0]
    found = (g.group[copies] == g.group[base[copies]]).mean()
    truth = np.where(base >= 0, base, np.arange(args.n))
    wrong = sum(1 for x, y, _ in g.edges if truth[x] != truth[y])
    print(f"near-duplicate search, {args.n} synthetic signatures ({len(copies)} planted copies)")
    print(f"  search (LSH + checks + groups): {wall:.1f} s wall, {cpu:.1f} s CPU, 1 process")
    print(f"  candidate pairs checked: {g.candidates}; edges: {len(g.edges)} ({wrong} wrong)")
    print(f"  planted copies found: {found:.2%}; kept: {(g.match < 0).sum()}")
    print(f"  (making the signatures: {made:.1f} s; load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
