"""``bptdata review`` on a 100,000-row meshes dataset: server start to the first page and thumbnails.

Run: ``.venv/bin/python bench/bench_review.py [--rows 100000] [--keep DIR]``

Synthesizes a meshes dataset the way ingest lays one out (units of 16 files: 13 kept rows of
tiny meshes and 3 filter rejects whose input files are tiny OBJ files on disk, quality scores
spread over 0..1), then, in a fresh process each time, times: the imports, building the review
index (the shards' small columns and the rejects table, no mesh), the first page's JSON over
HTTP, and the first page's first 24 thumbnails (made, then cached), and the time until every shard is
read (in the background: the first page shows what is read by then). Two starts side by side:
the second finds the thumbnails cached.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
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
from bptdata.record import Reject
from bptdata.schema import MESHES_SCHEMA, METRIC_FIELDS, TRIPLE_I16, TRIPLE_I32, triples_column

KEPT, REJECTED = 13, 3  # per unit of 16 files, as the default preset's files_per_unit
TETRA = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [0, 2, 3]], np.int32)

MEASURE = textwrap.dedent(
    """
    import http.client, json, sys, threading, time
    t0 = time.perf_counter()
    from bptdata.review import ReviewServer
    from bptdata.dataset.write import arrow_without_pandas
    arrow_without_pandas()  # as the review command does
    t1 = time.perf_counter()
    s = ReviewServer(sys.argv[1], port=0)
    t2 = time.perf_counter()
    threading.Thread(target=s.serve_forever, daemon=True).start()
    def get(path):
        c = http.client.HTTPConnection("127.0.0.1", s.port, timeout=120)
        c.request("GET", path, headers={"X-Review-Token": s.token,
                                        "Host": f"127.0.0.1:{s.port}"})
        r = c.getresponse(); body = r.read(); c.close()
        assert r.status == 200, (path, r.status, body[:200])
        return body
    page = json.loads(get("/api/page?limit=60"))
    t3 = time.perf_counter()
    cpu = time.process_time()  # this process's CPU seconds to the first page (the host's load aside)
    kinds = [it["reason"] for it in page["items"][:24]]
    for it in page["items"][:24]:
        get(f"/api/thumb/{it['id']}")
    t4 = time.perf_counter()
    while sys.argv[2] == "1" and not json.loads(get("/api/meta"))["complete"]:
        time.sleep(0.05)
    t5 = time.perf_counter()
    page2 = json.loads(get("/api/page?limit=60"))
    t6 = time.perf_counter()
    s.shutdown(); s.server_close()
    print(json.dumps({"items": s.index.n, "import": t1 - t0, "start": t2 - t1,
                      "first_page": t3 - t0, "cpu": cpu, "read_at_first": page["shards_read"],
                      "thumbs24": t4 - t3, "rejects_in_24": sum(k != "kept" for k in kinds),
                      "all_read": t5 - t0, "full_page": t6 - t5}))
    """
)


def tiny_mesh(rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, 128, (4, 3)).astype(np.int16)


def obj_bytes(v: np.ndarray) -> bytes:
    lines = [f"v {x} {y} {z}" for x, y, z in v.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in TETRA.tolist()]
    return ("\n".join(lines) + "\n").encode()


def synthesize(out: Path, inputs: Path, rows: int, seed: int = 0) -> None:
    """A finished meshes dataset of ``rows`` kept tiny meshes plus their units' filter rejects."""
    rng = np.random.default_rng(seed)
    units = -(-rows // KEPT)
    inputs.mkdir(parents=True, exist_ok=True)
    for u in range(units):
        n = min(KEPT, rows - u * KEPT)
        verts = [tiny_mesh(rng) for _ in range(n)]
        cols = {
            "uid": pa.array(
                [hashlib.blake2b(v.tobytes(), digest_size=16).hexdigest() for v in verts]
            ),
            "source": pa.array([f"kit{u % 50:02d}/mesh-{u:05d}-{k:02d}.obj" for k in range(n)]),
            "root": pa.array([0] * n, pa.int32()),
            "vertices": triples_column(verts, TRIPLE_I16),
            "faces": triples_column([TETRA] * n, TRIPLE_I32),
            "num_vertices": pa.array([4] * n, pa.int32()),
            "num_faces": pa.array([4] * n, pa.int32()),
        }
        for f in METRIC_FIELDS:
            value = rng.random(n) if f.name == "quality" else np.zeros(n)
            cols[f.name] = pa.array(value).cast(f.type)
        cols["file_sha256"] = pa.array([hashlib.sha256(obj_bytes(v)).hexdigest() for v in verts])
        cols["review"] = pa.array([""] * n)
        cols["review_overrode"] = pa.array([""] * n)
        rejects = []
        for k in range(REJECTED):
            v = tiny_mesh(rng)
            rel = f"kit{u % 50:02d}/scan-{u:05d}-{k}.obj"
            data = obj_bytes(v)
            (inputs / rel).parent.mkdir(parents=True, exist_ok=True)
            (inputs / rel).write_bytes(data)
            metrics = {
                "num_faces": 4,
                "num_vertices": 4,
                "quality": float(rng.random()),
                "file_sha256": hashlib.sha256(data).hexdigest(),
            }
            rejects.append(Reject(rel, "filter", "decimated_scan", "quality=0.3", metrics))
        table = pa.table(cols, schema=MESHES_SCHEMA)
        write_unit(out, u, UnitResult(table, rejects, {}, discovered=n + REJECTED))
    config = {"filters": {"min_quality": 0.5}, "load": {}, "quantize": {"bits": 7}}
    finalize(out, {"kind": "meshes", "config": config, "inputs": [str(inputs)]}, units)


def measure(dataset: Path, all_read: bool) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", MEASURE, str(dataset), str(int(all_read))],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--keep", type=Path, help="write the dataset here (and reuse it)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        dataset = root / "meshes"
        if not (dataset / "manifest.json").exists():
            t = time.perf_counter()
            synthesize(dataset, root / "inputs", args.rows)
            print(
                f"synthesized {args.rows} kept rows in {time.perf_counter() - t:.0f} s",
                file=sys.stderr,
            )
        shards = len(json.loads((dataset / "manifest.json").read_text())["shards"])
        print(f"dataset: {args.rows} kept rows + filter rejects, {shards} shards")
        with open("/proc/loadavg") as fh:
            load = fh.read().split()[0]
        print(f"host: {os.cpu_count()} CPUs, load average {load} at the start")
        print(
            f"{'start':7s} {'import':>7s} {'server':>7s} {'1st page':>9s} {'its CPU':>8s} "
            f"{'shards read':>12s} {'24 thumbs':>10s} {'rejects':>8s} {'all read':>9s} "
            f"{'page then':>10s}"
        )
        items = 0
        for name in ("cold", "cached"):  # the second finds the 24 thumbnails made
            r = measure(dataset, all_read=name == "cold")
            items = max(items, r["items"])
            done = f"{r['all_read']:8.2f}s {r['full_page']:9.3f}s" if name == "cold" else ""
            print(
                f"{name:7s} {r['import']:6.2f}s {r['start']:6.2f}s {r['first_page']:8.2f}s "
                f"{r['cpu']:7.2f}s {r['read_at_first']:5d}/{shards:<6d} {r['thumbs24']:9.2f}s "
                f"{r['rejects_in_24']:8d} {done}"
            )
        print(f"items: {items}; 1st page: from the process's start (imports included) to")
        print("the first page's JSON; its CPU: that process's CPU seconds by then;")
        print("shards read: how many the page had seen then (the rest are read in the background);")
        print("24 thumbs: the first page's first 24 thumbnails (3 of 16 are rejects, loaded again")
        print("from their input files in a sandbox child); all read: process start to every shard")
        print("read; page then: a page in the full order once all is read")
    return 0


if __name__ == "__main__":
    sys.exit(main())
