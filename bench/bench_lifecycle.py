"""Benchmark of the stage lifecycle against an older bptdata: the same bytes, the same CPU time.

Runs ``ingest`` with the default and the reference preset, then ``tokenize`` of the default
meshes dataset, with this tree and with another (``--base``, e.g. a worktree of 070032e with its C
extensions built in place), alternately, each step in a fresh process (its CPU seconds, children
included, from ``wait4``). Then compares every shard and rejects table by content: the layout
may have moved them (0.1: ``shard-*.parquet`` and ``rejects.parquet`` at the top; now under
``data/`` and ``rejects/``), so files are matched by name. Prints, per step, bytes-equal yes/no
and the median CPU seconds of each tree.

Usage: python bench/bench_lifecycle.py --base /tmp/base-070032e [--src DIR] [--repeat 2]
       [--points 8192] [--workers 1]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SRC = ROOT.parent / "shared" / "corpus"

#: one step, run in its own process with the tree under test first on sys.path
STEP = """
import multiprocessing, sys
kind, src, out, points, workers = sys.argv[1:6]
if kind == "tokenize":
    from bptdata.tokenize import tokenize_dataset
    tokenize_dataset(src, out, num_points=int(points), workers=int(workers))
else:
    from bptdata.ingest import ingest
    ingest([src], out, kind, workers=int(workers))
for child in multiprocessing.active_children():  # ingest leaves idle children to exit
    child.join()
"""

STEPS = [  # (name, pipeline or "tokenize", input: the source folder or a step's output)
    ("ingest default", "default", None),
    ("ingest reference", "reference", None),
    ("tokenize", "tokenize", "ingest default"),
]


def run_step(tree: Path, kind: str, src: Path, out: Path, points: int, workers: int) -> float:
    """CPU seconds (user + system, the step's process and its children) of one step."""
    env = {**os.environ, "PYTHONPATH": str(tree), "TQDM_DISABLE": "1"}
    args = [sys.executable, "-c", STEP, kind, str(src), str(out), str(points), str(workers)]
    proc = subprocess.Popen(args, env=env, cwd=out.parent, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    err = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{tree}: {kind} failed:\n{err[-3000:]}")
    return usage.ru_utime + usage.ru_stime


def contents(folder: Path) -> dict[str, str]:
    """sha256 of each shard and rejects table in a dataset folder, by file name."""
    found = {}
    for p in sorted(folder.rglob("*.parquet")):
        rel = p.relative_to(folder).parts
        if rel[0] in ("_units", "_stage"):
            continue
        found[p.name] = hashlib.sha256(p.read_bytes()).hexdigest()
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="the other tree (its repo root)")
    ap.add_argument("--src", type=Path, default=DEFAULT_SRC)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--points", type=int, default=8192)
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    trees = {"base": a.base.resolve(), "this": ROOT}
    cpu = {(t, s): [] for t in trees for s, _, _ in STEPS}
    same = {s: True for s, _, _ in STEPS}
    files = {s: 0 for s, _, _ in STEPS}
    tmp = Path(tempfile.mkdtemp(prefix="bench-lifecycle-"))
    start = time.perf_counter()
    try:
        for rep in range(a.repeat):
            order = list(trees) if rep % 2 == 0 else list(trees)[::-1]  # alternate who goes first
            outs = {}
            for t in order:
                for step, kind, source in STEPS:
                    out = tmp / f"{rep}-{t}" / step.replace(" ", "-")
                    out.parent.mkdir(parents=True, exist_ok=True)
                    src = a.src if source is None else outs[(t, source)]
                    cpu[(t, step)].append(run_step(trees[t], kind, src, out, a.points, a.workers))
                    outs[(t, step)] = out
            for step, _, _ in STEPS:
                base, this = contents(outs[("base", step)]), contents(outs[("this", step)])
                same[step] &= base == this and bool(base)
                files[step] = len(this)
            shutil.rmtree(tmp / f"{rep}-base")
            shutil.rmtree(tmp / f"{rep}-this")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"input: {a.src} ({a.repeat} repeats, alternated; tokenize with {a.points} points)")
    print(f"base: {trees['base']}  this: {trees['this']}")
    print(
        f"{'step':<18} {'files':>5} {'bytes equal':>11} {'base CPU s':>11} {'this CPU s':>11} {'this/base':>9}"
    )
    rows = {}
    for step, _, _ in STEPS:
        b, t = statistics.median(cpu[("base", step)]), statistics.median(cpu[("this", step)])
        rows[step] = {"files": files[step], "same": same[step], "base_cpu_s": b, "this_cpu_s": t}
        flag = "yes" if same[step] else "NO"
        print(f"{step:<18} {files[step]:>5} {flag:>11} {b:>11.2f} {t:>11.2f} {t / b:>9.3f}")
    print(f"({time.perf_counter() - start:.0f} s wall in all)")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
