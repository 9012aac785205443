"""Ingest's CPU per file with near-duplicate search on and off, side by side.

Runs ``bptdata ingest`` on the same folders with the default preset's settings, ``[neardup]
mode`` ``reject`` and ``off``, alternately (who goes first alternates too), each run in a fresh
process; CPU seconds are user + system of that process and its children (the sandbox
children that load the files), from ``wait4``. Prints the CPU per discovered file of each mode,
the ratio, and the ``neardup`` step's own share (signatures in the units' children) from the
returned timings.

Example
-------
    nice -n 10 python bench/bench_ingest_neardup.py ../shared/corpus/artist --repeat 2
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

STEP = """
import json, multiprocessing, sys
from bptdata.ingest import ingest
m = ingest(sys.argv[1].split(","), sys.argv[2], sys.argv[3], workers=int(sys.argv[4]))
for child in multiprocessing.active_children():  # ingest leaves idle children to exit
    child.join()
print(json.dumps({"files": m["counts"]["discovered"], "cpu_s": m["timings"]["cpu_s"]}))
"""


def run(sources: list[str], out: Path, pipe: Path, workers: int) -> tuple[float, dict]:
    """CPU seconds (the run's process and its children) and what the run reported."""
    args = [sys.executable, "-c", STEP, ",".join(sources), str(out), str(pipe), str(workers)]
    env = {**os.environ, "TQDM_DISABLE": "1"}
    proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    text = proc.stdout.read().decode()
    proc.stdout.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"ingest failed ({pipe.stem})")
    return usage.ru_utime + usage.ru_stime, json.loads(text.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sources", nargs="+", type=Path)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-neardup-"))
    modes = ("off", "reject")
    cpu = {m: [] for m in modes}
    step = {m: [] for m in modes}
    files = 0
    try:
        for mode in modes:
            (tmp / f"{mode}.toml").write_text(f'name = "{mode}"\n[neardup]\nmode = "{mode}"\n')
        for rep in range(a.repeat):
            for mode in modes if rep % 2 == 0 else modes[::-1]:
                out = tmp / f"out-{mode}"
                shutil.rmtree(out, ignore_errors=True)
                srcs = [str(s.resolve()) for s in a.sources]
                seconds, got = run(srcs, out, tmp / f"{mode}.toml", a.workers)
                files = got["files"]
                cpu[mode].append(seconds)
                step[mode].append(got["cpu_s"].get("neardup", 0.0))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"input: {', '.join(map(str, a.sources))}: {files} files, {a.repeat} runs per mode")
    for mode in modes:
        per = [1000 * c / files for c in cpu[mode]]
        print(
            f"  neardup {mode:<7} CPU per file {min(per):7.1f} ms (runs: "
            + ", ".join(f"{p:.1f}" for p in per)
            + f"); signatures {1000 * min(step[mode]) / files:.1f} ms"
        )
    print(f"  reject / off: {min(cpu['reject']) / min(cpu['off']):.3f} (best runs)")


if __name__ == "__main__":
    main()
