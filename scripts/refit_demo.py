"""The review loop on a generated collection: 40 decisions the shipped quality model gets wrong,
a refit with them, and an ingest with the refitted model.

The collection: noisy closed surfaces (bptdata.demo.corpus.noisy_scan, one folder per surface)
decimated with fast-simplification to 260-420 faces, which the shipped model scores as artist
meshes, and generated artist assets. A curator's 40 reject decisions on the scans the model
keeps are written to the dataset's review.jsonl (as ``bptdata review`` writes them); then
``scripts/fit_quality.py --decisions`` refits (its held-out tables: before and after) and
writes the model, and the collection, with more surfaces never decided on, is ingested again
with a pipeline TOML that names it.

Usage: python scripts/refit_demo.py --cache CACHE_DIR [--work DIR]  (scripts/quality_data.py's cache)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import fit_quality  # noqa: E402

from bptdata.dataset import iter_records, read_rejects  # noqa: E402
from bptdata.demo.corpus import generate_corpus, noisy_scan  # noqa: E402
from bptdata.ingest import ingest  # noqa: E402
from bptdata.ingest.config import load_pipeline  # noqa: E402
from bptdata.review import DecisionLog, ReviewIndex  # noqa: E402

TARGETS = (260, 300, 360, 420)
DECIDED = 40


def write_collection(folder: Path, seeds: range) -> None:
    import fast_simplification
    import trimesh

    for s in seeds:
        m = noisy_scan(7000 + s, subdivisions=4, noise=0.003 + 0.001 * (s % 4))
        v, f = np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)
        for t in TARGETS:
            dv, df = fast_simplification.simplify(v, f, target_reduction=1 - t / len(f))
            out = folder / f"scan-{s:02d}" / f"dec-{t}.obj"
            out.parent.mkdir(parents=True, exist_ok=True)
            trimesh.Trimesh(dv, df, process=False).export(out)


def outcome(dataset: Path, prefix: str) -> tuple[int, int]:
    """(kept, rejected) files under ``prefix``."""
    kept = sum(r["source"].startswith(prefix) for r in iter_records(dataset, ["source"]))
    rej = sum(s.startswith(prefix) for s in read_rejects(dataset).column("source").to_pylist())
    return kept, rej


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, required=True, help="quality_data.py's cache folder")
    ap.add_argument("--work", type=Path, help="work folder [a temporary one]")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="refit-demo-"))
    coll = work / "collection"
    write_collection(coll / "decided", range(0, 16))
    write_collection(coll / "unseen", range(16, 28))  # never decided on
    generate_corpus(coll / "assets", seed=11, artist=16, scans=0)
    meshes = work / "meshes"
    ingest([coll], meshes, "default")
    ix = ReviewIndex(meshes)
    wrong = [i for i in ix.order if ix.source[i].startswith("decided/") and ix.reason[i] == "kept"]
    log = DecisionLog(meshes / "review.jsonl")
    for i in sorted(wrong, key=lambda i: ix.source[i])[:DECIDED]:
        log.append(ix.sha256[i], ix.source[i], "reject", "a decimated scan")
    print(
        f"{len(wrong)} decimated scans of decided/ kept by the shipped model; "
        f"{min(DECIDED, len(wrong))} reject decisions written to {log.path}"
    )
    model = work / "quality-reviewed.json"
    rc = fit_quality.main(
        ["--cache", str(args.cache), "--decisions", str(log.path), "--out", str(model)]
    )
    if rc:
        return rc
    toml = work / "reviewed.toml"
    toml.write_text('name = "reviewed"\n[filters]\nquality_model = "quality-reviewed.json"\n')
    again = work / "meshes-refit"
    ingest([coll], again, load_pipeline(toml))
    print(f"\n{'ingest of the collection':34s} {'shipped model':>22s} {'refitted model':>22s}")
    for prefix, what in (
        ("decided/", "decided/ (kept, rejected)"),
        ("unseen/", "unseen/ (kept, rejected)"),
        ("assets/", "assets/ (kept, rejected)"),
    ):
        print(f"{what:34s} {str(outcome(meshes, prefix)):>22s} {str(outcome(again, prefix)):>22s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
