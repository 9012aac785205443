"""Benchmark of the quality filter's cost: ingest's per-file CPU, this tree against another.

Runs ``process_file`` (load, quantize, metrics, filters, quality measures and score: a file's
whole work in an ingest child) with the default preset over every file of
../shared/corpus/labels.csv, in a fresh process per round, once with this tree's bptdata and
once with ``--base``'s (another checkout, its C extensions built in place), alternated
``--repeat`` times (this host is noisy). Prints CPU ms per file of each round, the median of
each tree and their ratio (target: at most 1.15).

Usage: python bench/bench_quality.py --base /tmp/base-q [--repeat 3]
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "corpus"

CHILD = """
import sys, time
from bptdata.ingest.config import load_pipeline
from bptdata.ingest.process import process_file
cfg = load_pipeline("default")
files = sys.argv[1:]
process_file(files[0], cfg, sys.argv[1].rsplit("/", 1)[0])  # imports and caches warm
start = time.process_time()
for p in files:
    process_file(p, cfg, p.rsplit("/", 1)[0])
print(1000 * (time.process_time() - start) / len(files))
"""


def files(corpus: Path) -> list[str]:
    with open(corpus / "labels.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["kind"].strip() in ("artist", "scan", "dense")]
    return [str(corpus / r["path"]) for r in rows]


def round_ms(tree: Path, paths: list[str]) -> float:
    """CPU ms per file of one fresh process running ``tree``'s bptdata."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, *paths], env=env, capture_output=True, text=True, check=True
    )
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="the other checkout")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--corpus", type=Path, default=CORPUS)
    args = ap.parse_args()
    paths = files(args.corpus)
    got: dict[str, list[float]] = {"base": [], "this": []}
    for i in range(args.repeat):
        for name, tree in (("base", args.base), ("this", ROOT)):
            got[name].append(round_ms(tree, paths))
            print(f"round {i + 1} {name:4s} {got[name][-1]:7.2f} ms/file", flush=True)
    base, this = statistics.median(got["base"]), statistics.median(got["this"])
    print(f"{len(paths)} files: base {base:.2f} ms/file, this {this:.2f}, ratio {this / base:.3f}")


if __name__ == "__main__":
    main()
