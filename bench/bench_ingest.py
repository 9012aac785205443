"""Benchmark of ``bptdata ingest``: files/s, seconds per stage, 1 vs 2 workers, peak memory.

Runs the default preset on the artist corpus (../shared/corpus/artist, 223 GLBs) with 1 and 2
workers, side by side in one process (this machine's cores are shared, so compare ratios), each
``--repeat`` times (alternated), best and median wall time reported. Targets (issue 3): the
per-file cost outside the load (trimesh's parse) at most the load itself; 2 workers at least 1.8x
one. Stage figures are CPU ms per discovered file, in the process that does the stage: ``load``
(reading the file once, trimesh's parse, the scene flattening; ``(parse)`` is trimesh's
``load_scene`` alone), ``precheck``, ``quantize``, ``metrics``, ``filter``, ``hash`` and
``write`` in the sandbox children, ``sandbox`` their own cost per file (setting the file's
memory budget), ``supervise`` the main process while they work (forking them, sending units,
receiving markers), ``commit`` the dedup, links, rewrites and manifest.
The wall time of the unit phase and of the serial dedup/commit/manifest phase are printed apart.

``--copies K`` ingests K copies of SRC as K separate roots in one run, for K times the work
(the fixed costs of a run, pool and sandbox start-up, weigh less); every copy after the first is
rejected as ``duplicate`` at commit, so the commit figure then is that of a corpus of duplicates,
not of SRC.

Each repeat also runs the same per-file work (``process_file`` on every file) in 1 and in 2
bare forked processes sharing the files one by one: the host's own ceiling for 2 workers / 1,
measured in the same minutes (this machine's cores are shared with other jobs), and a pure-Python
busy loop in 1 and 2 processes: what the host gives work that shares nothing.

Usage: python bench/bench_ingest.py [SRC] [--repeat N] [--copies K] [--pipeline NAME|FILE]
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from bptdata.ingest.stage import ingest

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SRC = ROOT.parent / "shared" / "corpus" / "artist"
STAGES = [
    "precheck",
    "load",
    "quantize",
    "metrics",
    "filter",
    "hash",
    "write",
    "sandbox",
    "supervise",
    "commit",
]
OUTSIDE = [s for s in STAGES if s != "load"]  # the work outside the load


def run(srcs: list[Path], workers: int, pipeline: str = "default") -> dict:
    out = Path(tempfile.mkdtemp(prefix=f"bench-ingest-w{workers}-"))
    try:
        cpu0 = _cpu()
        start = time.perf_counter()
        m = ingest(srcs, out / "meshes", pipeline, workers=workers)
        wall = time.perf_counter() - start
        for child in multiprocessing.active_children():  # ingest leaves idle children to exit
            child.join()  # on their own; their CPU counts once they are reaped
        cpu = _cpu() - cpu0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    timings = m["timings"]
    t = dict(timings["cpu_s"])  # the steps' CPU seconds, then this process's
    t["supervise"] = timings["driver_cpu_s"]["units"]
    t["commit"] = t.get("commit", 0.0) + timings["driver_cpu_s"]["commit"]
    t["wall_process"], t["wall_commit"] = timings["wall_s"]["units"], timings["wall_s"]["commit"]
    files = m["counts"]["discovered"]
    return {**t, "wall": wall, "cpu": cpu, "files": files, "kept": m["counts"]["kept"]}


def reference_load(files: list[str]) -> float:
    """CPU seconds of the reference's load call, ``trimesh.load(path, force="mesh",
    process=False)`` (the authors' ``load_process_mesh``), over ``files``."""
    import trimesh

    start = time.process_time()
    for p in files:
        try:
            trimesh.load(p, force="mesh", process=False)
        except Exception:
            pass
    return time.process_time() - start


def _work(files: list[tuple[str, str]], pipeline: str, taken) -> None:
    from bptdata.ingest.config import load_pipeline
    from bptdata.ingest.process import process_file

    cfg = load_pipeline(pipeline)
    while True:
        with taken.get_lock():  # the next file, largest first: balanced to the last file
            k = taken.value
            taken.value += 1
        if k >= len(files):
            return
        path, root = files[k]
        process_file(path, cfg, root)


def loaded_files(srcs: list[Path], pipeline: str) -> list[tuple[str, str]]:
    """The files ingest hands to ``process_file`` (discovered, not rejected on discovery), each
    with its input folder (ingest's checks of the file against it, as it is opened, count)."""
    from bptdata.ingest.config import load_pipeline
    from bptdata.ingest.discover import discover

    cfg = load_pipeline(pipeline)
    roots = [os.path.abspath(s) for s in srcs]
    items, _ = discover(roots, cfg.discover, cfg.load.max_file_bytes)
    return [(os.path.join(roots[ri], rel), roots[ri]) for ri, rel, reason, _ in items if not reason]


def bare_split(files: list[tuple[str, str]], parts: int, pipeline: str) -> float:
    """Wall seconds of ``process_file`` over ``files`` shared by ``parts`` bare forked processes.

    No sandbox, no shard, no commit, and balanced file by file (each process takes the next
    file, largest first): how well this host runs the same per-file work on two cores at once,
    the ceiling for ingest's 2 workers / 1.
    """
    ctx = multiprocessing.get_context("fork")
    files = sorted(files, key=lambda f: -os.path.getsize(f[0]))
    taken = ctx.Value("i", 0)
    start = time.perf_counter()
    procs = [ctx.Process(target=_work, args=(files, pipeline, taken)) for _ in range(parts)]
    for pr in procs:
        pr.start()
    for pr in procs:
        pr.join()
    return time.perf_counter() - start


def _spin(n: int) -> None:
    x = 0
    for i in range(n):
        x += i * i


def spin_split(parts: int, n: int = 4_000_000) -> float:
    """Wall seconds of a pure-Python busy loop of ``n`` steps split over ``parts`` forked
    processes: what this host gives two processes that share nothing (no memory traffic)."""
    ctx = multiprocessing.get_context("fork")
    start = time.perf_counter()
    procs = [ctx.Process(target=_spin, args=(n // parts,)) for _ in range(parts)]
    for pr in procs:
        pr.start()
    for pr in procs:
        pr.join()
    return time.perf_counter() - start


def _cpu() -> float:
    """CPU seconds of this process and every finished descendant (workers, sandbox children)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", nargs="?", default=str(DEFAULT_SRC))
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--copies", type=int, default=1, help="K copies of SRC as K roots")
    ap.add_argument("--pipeline", default="default", help="preset name or TOML file")
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    src = Path(args.src)
    if not src.exists():
        raise SystemExit(f"{src}: not found (the artist corpus lives in ../shared/corpus)")
    copies = Path(tempfile.mkdtemp(prefix="bench-ingest-src-"))
    try:
        srcs = [src]
        if args.copies > 1:  # copies, not links: safe loading refuses links out of a root
            srcs = [shutil.copytree(src, copies / f"copy-{k}") for k in range(args.copies)]
        run(srcs, 1, args.pipeline)  # warm the page cache and the imports
        files = loaded_files(srcs, args.pipeline)
        best, walls, bare, spin = {}, {1: [], 2: []}, {1: [], 2: []}, {1: [], 2: []}
        kids_rss = None
        for _ in range(args.repeat):
            for w in (1, 2):  # alternated, so both see the same load from other jobs
                r = run(srcs, w, args.pipeline)
                walls[w].append(r["wall"])
                if w not in best or r["wall"] < best[w]["wall"]:
                    best[w] = r
            if kids_rss is None:  # the sandbox children's, before any bare process ran
                kids_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
            for w in (1, 2):  # and the host's ceiling, in the same minutes
                bare[w].append(bare_split(files, w, args.pipeline))
            for w in (1, 2):
                spin[w].append(spin_split(w))
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # before trimesh here
        ref = min(reference_load([p for p, _ in files]) for _ in range(2))  # the copies exist
    finally:
        shutil.rmtree(copies, ignore_errors=True)
    n = best[1]["files"]
    what = f"{src}" + (f" x {args.copies} copies as separate roots" if args.copies > 1 else "")
    print(f"bptdata ingest, pipeline {args.pipeline}, {what} ({n} files, {best[1]['kept']} kept)")
    head = f"{'workers':>8} {'wall s':>8} {'files/s':>8} {'cores':>6}  "
    print(head + " ".join(f"{s:>9}" for s in STAGES) + f" {'(parse)':>9}")
    for w, r in best.items():
        per = " ".join(f"{1000 * r.get(s, 0) / n:>7.2f}ms" for s in STAGES + ["parse"])
        busy = r["cpu"] / r["wall"]  # CPU seconds per wall second: how many cores it got
        print(f"{w:>8} {r['wall']:>8.2f} {n / r['wall']:>8.1f} {busy:>6.2f}  {per}")
    for w, r in best.items():
        print(
            f"wall, {w} worker(s): units {r['wall_process']:.3f} s, dedup + commit + manifest "
            f"{r['wall_commit']:.3f} s, the rest (discover, set-up) "
            f"{r['wall'] - r['wall_process'] - r['wall_commit']:.3f} s"
        )
    r = best[1]
    outside = sum(r.get(s, 0) for s in OUTSIDE)
    print(
        f"per file (1 worker): load {1000 * r['load'] / n:.2f} ms; everything else "
        f"({', '.join(OUTSIDE)}) {1000 * outside / n:.2f} ms "
        f"= {outside / r['load']:.2f}x the load (target <= 1.0)"
    )
    flatten = r["load"] - r["parse"]  # bptdata's scene flattening and array checks
    print(
        f"  strictly: trimesh.load_scene {1000 * r['parse'] / n:.2f} ms; everything else, the "
        f"scene flattening included, {1000 * (outside + flatten) / n:.2f} ms "
        f"= {(outside + flatten) / r['parse']:.2f}x"
    )
    total = outside + r["load"]
    print(
        f"  for comparison: the reference's trimesh.load(force='mesh') {1000 * ref / n:.2f} ms a "
        f"file; bptdata's whole per-file cost (load included) {1000 * total / n:.2f} ms "
        f"= {total / ref:.2f}x it"
    )
    med = {w: statistics.median(v) for w, v in walls.items()}
    paired = statistics.median(a / b for a, b in zip(walls[1], walls[2]))
    print(
        f"speed-up 2 workers / 1: best {best[1]['wall'] / best[2]['wall']:.2f}x, median "
        f"{med[1] / med[2]:.2f}x, median of the run-by-run ratios {paired:.2f}x over "
        f"{args.repeat} alternated runs (target >= 1.8); "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    bare_paired = statistics.median(a / b for a, b in zip(bare[1], bare[2]))
    print(
        f"the host's ceiling, in the same runs: the same per-file work (process_file) dealt to 1 "
        f"and 2 bare forked processes, no sandbox, shard or commit: best {min(bare[1]) / min(bare[2]):.2f}x, "
        f"median {statistics.median(bare[1]) / statistics.median(bare[2]):.2f}x, run by run "
        f"{bare_paired:.2f}x"
    )
    spin_paired = [a / b for a, b in zip(spin[1], spin[2])]
    print(
        f"  and a pure-Python busy loop in 1 and 2 processes (no memory traffic), same runs: best "
        f"{min(spin[1]) / min(spin[2]):.2f}x, run by run {statistics.median(spin_paired):.2f}x "
        f"(from {min(spin_paired):.2f}x to {max(spin_paired):.2f}x)"
    )
    spread = ", ".join(
        f"{what} {w}: {min(v):.3f} to {max(v):.3f} s"
        for what, d in (("ingest", walls), ("bare", bare))
        for w, v in d.items()
    )
    print(f"wall over the runs (this host's noise): {spread}")
    print(
        f"peak memory (max RSS): this benchmark's main process after its ingest runs "
        f"{own:.0f} MiB, largest sandbox child {kids_rss:.0f} MiB (of the first runs)"
    )


if __name__ == "__main__":
    main()
