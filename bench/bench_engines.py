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
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "corpus"


def corpus_subset(tmp: Path, n: int) -> tuple[Path, str]:
    """A folder of ``n`` artist files (copied from ../shared/corpus, or generated ones).

    Copies, not links: ingest's safe loading refuses a link that leads out of its input root.
    """
    src = tmp / "src"
    labels = CORPUS / "labels.csv"
    if labels.exists():
        with open(labels, newline="") as fh:
            paths = [r["path"] for r in csv.DictReader(fh) if r["kind"] == "artist"][:n]
        for rel in paths:
            dst = src / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(CORPUS / rel, dst)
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

    from bptdata.ray_engine import remove_temp_dir, start_local_ray

    tmp = Path(tempfile.mkdtemp(prefix="bench-engines-"))
    rows, first, first_out = [], {}, {}
    load = [os.getloadavg()[0]]
    try:
        src, what = corpus_subset(tmp, args.files)
        print(f"input: {what}", flush=True)
        inputs = {"ingest": src, "tokenize": tmp / "ingest-local-1-0"}
        # local runs first: a process that holds a Ray connection leaves Ray's signal handlers
        # in the children it forks, which print a stack trace when they are terminated
        for engine in ("local", "ray"):
            if engine == "ray":
                t = time.perf_counter()
                ray_tmp = start_local_ray(2)
                ray_start = time.perf_counter() - t
            for stage in ("ingest", "tokenize"):
                for workers in (1, 2):
                    best = float("inf")
                    for r in range(args.repeats):
                        out = tmp / f"{stage}-{engine}-{workers}-{r}"
                        t = time.perf_counter()
                        m = run_stage(stage, inputs[stage], out, engine, workers, args.points)
                        best = min(best, time.perf_counter() - t)
                        files = shard_bytes(out)
                        if stage not in first:
                            first[stage], first_out[stage] = files, out
                        elif files != first[stage]:
                            sys.exit(f"{stage} {engine} x{workers}: shards differ from {first_out}")
                    items, kept = m["counts"]["discovered"], m["counts"]["kept"]
                    if not kept:
                        sys.exit(f"{stage} {engine} x{workers}: nothing kept: {m['counts']}")
                    rows.append((stage, engine, workers, items, best))
                    print(
                        f"  {stage:<8} {engine:<5} x{workers}: {items} in ({kept} kept) {best:.2f} s",
                        flush=True,
                    )
        ray.shutdown()
        remove_temp_dir(ray_tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load.append(os.getloadavg()[0])

    print(f"\nRay local instance start-up (once, not in the times below): {ray_start:.1f} s")
    print("shards byte-identical across all four configurations: yes")
    print(
        f"1-minute load average at start / end: {load[0]:.1f} / {load[1]:.1f} ({os.cpu_count()} CPUs)\n"
    )
    print("| stage | engine | workers | items | seconds | items/s | vs local x1 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    base = {}
    for stage, engine, workers, items, sec in sorted(rows, key=lambda r: r[0] != "ingest"):
        base.setdefault(stage, sec)
        print(
            f"| {stage} | {engine} | {workers} | {items} | {sec:.2f} | {items / sec:.1f} "
            f"| {base[stage] / sec:.2f}x |"
        )


if __name__ == "__main__":
    main()
