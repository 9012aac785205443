"""Benchmark of the engines: ingest and tokenize throughput, local pool vs Ray, 1 and 2 workers.

Input: the artist files of ../shared/corpus when present (else a generated demo corpus of the
same size, ``bptdata.demo.generate_corpus``). Every configuration runs the same stage into a
fresh folder, side by side in one process, and checks that its shards equal the first run's.
Ray runs share one local Ray instance started once (its start-up time is printed apart); each
Ray run's time includes submitting its tasks and Ray's workers importing bptdata on first use.

Usage::

    .venv/bin/python bench/bench_engines.py [--files 120] [--points 50000] [--repeats 1]
"""

from __future__ import annotations

import argparse
import csv
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "corpus"
CONFIGS = [("local", 1), ("local", 2), ("ray", 1), ("ray", 2)]


def corpus_subset(tmp: Path, n: int) -> tuple[Path, str]:
    """A folder of ``n`` artist files (symlinks into ../shared/corpus, or generated ones)."""
    src = tmp / "src"
    labels = CORPUS / "labels.csv"
    if labels.exists():
        with open(labels, newline="") as fh:
            paths = [r["path"] for r in csv.DictReader(fh) if r["kind"] == "artist"][:n]
        for rel in paths:
            dst = src / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.symlink_to(CORPUS / rel)
        return src, f"{len(paths)} artist files of ../shared/corpus"
    from bptdata.demo import generate_corpus

    c = generate_corpus(src, seed=0, artist=n, scans=0)
    for rel in c.broken + c.duplicate:
        (src / rel).unlink()
    return src, f"{len(c.artist)} generated artist-like files (../shared absent)"


def shard_bytes(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def run_stage(stage: str, src: Path, out: Path, engine: str, workers: int, points: int) -> dict:
    if stage == "ingest":
        from bptdata.ingest import ingest

        return ingest([src], out, workers=workers, engine=engine)
    from bptdata.tokenize_stage import tokenize_dataset

    return tokenize_dataset(
        src, out, num_points=points, workers=workers, engine=engine, shard_rows=8
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--files", type=int, default=120, help="corpus files to ingest")
    ap.add_argument("--points", type=int, default=50_000, help="tokenize: points per mesh")
    ap.add_argument("--repeats", type=int, default=1, help="best of this many runs each")
    args = ap.parse_args()

    import ray

    from bptdata.ray_engine import start_local_ray

    tmp = Path(tempfile.mkdtemp(prefix="bench-engines-"))
    try:
        src, what = corpus_subset(tmp, args.files)
        print(f"input: {what}", flush=True)
        t = time.perf_counter()
        ray_tmp = start_local_ray(2)
        ray_start = time.perf_counter() - t
        rows = []
        meshes = None
        for stage in ("ingest", "tokenize"):
            stage_src = src if stage == "ingest" else meshes
            first = None
            for engine, workers in CONFIGS:
                best = float("inf")
                for r in range(args.repeats):
                    out = tmp / f"{stage}-{engine}-{workers}-{r}"
                    t = time.perf_counter()
                    m = run_stage(stage, stage_src, out, engine, workers, args.points)
                    best = min(best, time.perf_counter() - t)
                    files = shard_bytes(out)
                    if first is None:
                        first, first_out = files, out
                    elif files != first:
                        sys.exit(f"{stage} {engine} x{workers}: shards differ from {first_out}")
                items = m["counts"]["discovered"]
                rows.append((stage, engine, workers, items, best))
                print(f"  {stage:<8} {engine:<5} x{workers}: {items} in {best:.2f} s", flush=True)
            if stage == "ingest":
                meshes = first_out
        ray.shutdown()
        shutil.rmtree(ray_tmp, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"\nRay local instance start-up (once, not in the times below): {ray_start:.1f} s")
    print("shards byte-identical across all four configurations: yes\n")
    print("| stage | engine | workers | items | seconds | items/s | vs local x1 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    base = {}
    for stage, engine, workers, items, sec in rows:
        base.setdefault(stage, sec)
        print(
            f"| {stage} | {engine} | {workers} | {items} | {sec:.2f} | {items / sec:.1f} "
            f"| {base[stage] / sec:.2f}x |"
        )


if __name__ == "__main__":
    main()
