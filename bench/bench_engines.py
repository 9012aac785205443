"""Benchmark of the engines: ingest and tokenize throughput, local pool vs Ray, 1 and 2 workers.

Input: the artist files of ../shared/corpus when present (else generated demo assets), each
copied ``--copies`` times under ``copy-K/`` so ingest has seconds of work (the copies go through
the whole pipeline; dedup rejects them at the end). Tokenize reads the meshes dataset of the
first ingest run. One local Ray instance is started first (its start-up time is printed apart);
then the four configurations run in turn, ``--repeats`` rounds, best time kept, each into a fresh
folder, and every run's shards are checked to equal the first run's.

Usage::

    .venv/bin/python bench/bench_engines.py [--files 223] [--copies 3] [--points 50000] [--repeats 3]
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


def corpus_subset(tmp: Path, n: int, copies: int) -> tuple[Path, str]:
    """A folder of ``copies`` x ``n`` artist files (from ../shared/corpus, or generated ones).

    Copies, not links: ingest's safe loading refuses a link that leads out of its input root.
    """
    src = tmp / "src"
    labels = CORPUS / "labels.csv"
    if labels.exists():
        with open(labels, newline="") as fh:
            paths = [r["path"] for r in csv.DictReader(fh) if r["kind"] == "artist"][:n]
        origin, what = CORPUS, "artist files of ../shared/corpus"
    else:
        from bptdata.demo import generate_corpus

        origin = tmp / "generated"
        paths = generate_corpus(origin, seed=0, artist=n, scans=0).artist
        what = "generated artist-like files (../shared absent)"
    for k in range(copies):
        for rel in paths:
            dst = src / f"copy-{k}" / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(origin / rel, dst)
    return src, f"{len(paths)} {what}, {copies} copies of each"


def shard_bytes(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def run_stage(stage: str, src: Path, out: Path, engine: str, workers: int, points: int) -> dict:
    if stage == "ingest":
        from bptdata.ingest.stage import ingest

        return ingest([src], out, workers=workers, engine=engine)
    from bptdata.tokenize import tokenize_dataset

    return tokenize_dataset(
        src, out, num_points=points, workers=workers, engine=engine, shard_rows=8
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--files", type=int, default=223, help="corpus files to ingest")
    ap.add_argument("--copies", type=int, default=3, help="copies of each file")
    ap.add_argument("--points", type=int, default=50_000, help="tokenize: points per mesh")
    ap.add_argument("--repeats", type=int, default=3, help="rounds; the best time is kept")
    args = ap.parse_args()

    import ray

    from bptdata.run.ray import remove_temp_dir, start_local_ray

    configs = [("local", 1), ("local", 2), ("ray", 1), ("ray", 2)]
    tmp = Path(tempfile.mkdtemp(prefix="bench-engines-"))
    best: dict[tuple, float] = {}
    counts: dict[tuple, dict] = {}
    first: dict[str, dict] = {}
    load = [os.getloadavg()[0]]
    try:
        src, what = corpus_subset(tmp, args.files, args.copies)
        print(f"input: {what}", flush=True)
        t = time.perf_counter()
        ray_tmp = start_local_ray(2)
        ray_start = time.perf_counter() - t
        inputs = {"ingest": src, "tokenize": None}
        for stage in ("ingest", "tokenize"):
            for r in range(args.repeats):
                for engine, workers in configs:
                    key = (stage, engine, workers)
                    out = tmp / f"{stage}-{engine}-{workers}-{r}"
                    t = time.perf_counter()
                    m = run_stage(stage, inputs[stage], out, engine, workers, args.points)
                    sec = time.perf_counter() - t
                    best[key] = min(best.get(key, float("inf")), sec)
                    counts[key] = m["counts"]
                    if not m["counts"]["kept"]:
                        sys.exit(f"{stage} {engine} x{workers}: nothing kept: {m['counts']}")
                    files = shard_bytes(out)
                    if stage not in first:
                        first[stage] = files
                        if stage == "ingest":
                            inputs["tokenize"] = out
                    elif files != first[stage]:
                        sys.exit(f"{stage} {engine} x{workers}: shards differ from the first run")
                    elif out != inputs["tokenize"]:
                        shutil.rmtree(out)
                    print(
                        f"  {stage:<8} {engine:<5} x{workers} round {r}: {sec:.2f} s",
                        file=sys.stderr,
                        flush=True,
                    )
        ray.shutdown()
        remove_temp_dir(ray_tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load.append(os.getloadavg()[0])

    print(f"\nRay local instance start-up (once, not in the times below): {ray_start:.1f} s")
    print("shards byte-identical across all runs: yes")
    print(
        f"1-minute load average at start / end: {load[0]:.1f} / {load[1]:.1f} ({os.cpu_count()} CPUs)"
    )
    print(f"best of {args.repeats} rounds; tokenize stores {args.points} points per mesh\n")
    print("| stage | engine | workers | items | kept | seconds | items/s | vs local x1 |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for (stage, engine, workers), sec in best.items():
        c = counts[(stage, engine, workers)]
        base = best[(stage, "local", 1)]
        print(
            f"| {stage} | {engine} | {workers} | {c['discovered']} | {c['kept']} | {sec:.2f} "
            f"| {c['discovered'] / sec:.1f} | {base / sec:.2f}x |"
        )


if __name__ == "__main__":
    main()
