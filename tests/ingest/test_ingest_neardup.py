"""Near-duplicates in ingest, end to end: turned, mirrored and re-triangulated copies of meshes
built here, written as OBJ and GLB, found and rejected (or grouped) the same way whatever the
worker count, the engine or a kill; the group column reaches the training rows and the split."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bptdata.dataset import iter_records, read_rejects
from bptdata.ingest.stage import ingest

from ..conftest import CORPUS, ROOT, need_shared
from ..test_neardup import chair, lamp, stairs, subdivided, table, turned
from .test_ingest_resume import dataset_bytes

PIPELINE = """
name = "near"
[discover]
files_per_unit = {per_unit}
[neardup]
mode = "{mode}"
"""


def _write(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    import trimesh

    trimesh.Trimesh(v, f, process=False).export(path)


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> Path:
    """x/: a chair, a table, a lamp, stairs and copies: the chair turned (GLB), mirrored and
    re-triangulated, the table turned; y/: every file of x/ slightly jittered (near-copies)."""
    src = tmp_path_factory.mktemp("near") / "in"
    (src / "x").mkdir(parents=True)
    (cv, cf), (tv, tf) = chair(), table()
    meshes = {
        "a_chair.obj": (cv, cf),
        "b_table.obj": (tv, tf),
        "c_chair_turned.glb": (turned(cv, 13), cf),
        "d_lamp.obj": lamp(),
        "e_chair_mirrored.obj": (turned(cv, 1), cf[:, ::-1]),
        "f_table_turned.obj": (turned(tv, 21), tf),
        "g_stairs.obj": stairs(),
        "h_chair_subdivided.obj": subdivided(turned(cv, 40), cf),
    }
    for name, (v, f) in meshes.items():
        _write(src / "x" / name, v, f)
    (src / "y").mkdir()
    rng = np.random.default_rng(1)
    for name, (v, f) in meshes.items():
        _write(src / "y" / name, v + rng.normal(0, 0.003, v.shape), f)
    return src


def _pipe(tmp_path: Path, mode: str, per_unit: int = 2) -> Path:
    p = tmp_path / f"{mode}-{per_unit}.toml"
    p.write_text(PIPELINE.format(mode=mode, per_unit=per_unit))
    return p


def _kept(out: Path) -> dict[str, dict]:
    return {r["source"]: r for r in iter_records(out, ["uid", "source", "group"])}


def test_reject_mode_keeps_one_per_group_and_names_it(assets, tmp_path):
    out = tmp_path / "reject"
    m = ingest([assets], out, _pipe(tmp_path, "reject"), workers=1)
    kept = _kept(out)
    assert sorted(kept) == ["x/a_chair.obj", "x/b_table.obj", "x/d_lamp.obj", "x/g_stairs.obj"]
    assert all(r["group"] == r["uid"] for r in kept.values())  # each the first of its group
    rej = {r["source"]: r for r in read_rejects(out).to_pylist()}
    assert m["counts"]["reasons"] == {"near_duplicate": 12}
    chair_copies = [s for s in rej if "chair" in s]
    assert len(chair_copies) == 7  # x's three copies, y's four
    for source, r in rej.items():
        assert (r["stage"], r["reason"]) == ("neardup", "near_duplicate")
        rep = next(k for k in kept if _shape(k) == _shape(source))
        assert r["detail"].startswith(f"near-duplicate of {rep} (kept), similarity ")
        assert float(r["detail"].rsplit(" ", 1)[1]) >= 0.9
        metrics = json.loads(r["metrics"])
        assert metrics["group"] == kept[rep]["uid"] and metrics["uid"] != kept[rep]["uid"]
    assert m["columns"][-1] == {"name": "group", "type": "string"}


def test_group_mode_keeps_all_with_the_representatives_uid(assets, tmp_path):
    out = tmp_path / "group"
    m = ingest([assets], out, _pipe(tmp_path, "group"), workers=1)
    assert m["counts"]["rejected"] == 0
    kept = _kept(out)
    assert len(kept) == 16
    for source, r in kept.items():
        rep = f"x/{'abdg'['chair table lamp stairs'.split().index(_shape(source))]}"
        (first,) = [k for k in kept if k.startswith(rep + "_")]
        assert r["group"] == kept[first]["uid"], source
    # the training rows carry the group, and the split keeps every group on one side
    from bptdata.split import is_val, split_key
    from bptdata.stats import compute_stats
    from bptdata.tokenize import tokenize_dataset

    train = tmp_path / "train"
    tokenize_dataset(out, train, num_points=32)
    rows = list(iter_records(train, ["uid", "source", "group"]))
    assert {r["source"]: r["group"] for r in rows} == {s: r["group"] for s, r in kept.items()}
    sides = {}
    for r in rows:
        sides.setdefault(r["group"], set()).add(is_val(split_key(r), 0.5))
    assert all(len(s) == 1 for s in sides.values()) and len(sides) == 4
    s = compute_stats(train, compare=False)["groups"]
    assert (s["groups"], s["rows"], s["grouped_rows"]) == (4, 16, 16)
    assert sorted(n for _, n in s["largest"]) == [2, 2, 4, 8]
    split = s["split"]
    assert split["train"]["rows"] + split["val"]["rows"] == 16
    assert split["train"]["groups"] + split["val"]["groups"] == 4


def _shape(source: str) -> str:
    return source.split("_")[1].split(".")[0]


def test_off_mode_writes_no_group_and_no_signatures(assets, tmp_path):
    out = tmp_path / "off"
    m = ingest([assets], out, _pipe(tmp_path, "off"), workers=1)
    assert m["counts"]["kept"] == 16 and "group" not in [c["name"] for c in m["columns"]]
    assert not list(out.glob("_units/*.near.parquet"))
    assert "group" not in next(iter(iter_records(out)))


def test_train_reports_rows_and_groups_per_split(assets, tmp_path):
    """``count_rows`` (what ``bptdata train`` prints and records) splits by group."""
    pytest.importorskip("torch")
    from bptdata.tokenize import tokenize_dataset
    from bptdata.train.data import count_rows, describe_counts

    out = tmp_path / "group"
    ingest([assets], out, _pipe(tmp_path, "group"), workers=1)
    tokenize_dataset(out, tmp_path / "train", num_points=32)
    c = count_rows(tmp_path / "train", 10_000, 0.5)
    assert c["split_by"] == "group"
    assert c["train"]["rows"] + c["val"]["rows"] == 16
    assert c["train"]["groups"] + c["val"]["groups"] == 4
    assert describe_counts(c).startswith(
        f"split by group (val_fraction 0.5): train {c['train']['rows']} rows in "
        f"{c['train']['groups']} groups"
    )


def test_same_bytes_across_workers_and_engines(assets, tmp_path):
    pipe = _pipe(tmp_path, "reject")
    runs = {}
    for w in (1, 2):
        ingest([assets], tmp_path / f"w{w}", pipe, workers=w)
        runs[w] = dataset_bytes(tmp_path / f"w{w}")
    assert runs[1] == runs[2]
    signatures = sorted(p.name for p in (tmp_path / "w1" / "_units").glob("*.near.parquet"))
    assert len(signatures) == 8  # one per unit, kept with the dataset for a later resume
    pytest.importorskip("ray")
    ingest([assets], tmp_path / "ray", pipe, workers=2, engine="ray")
    assert dataset_bytes(tmp_path / "ray") == runs[1]


@pytest.mark.slow
def test_sigkill_midway_then_resume(assets, tmp_path):
    pipe = _pipe(tmp_path, "reject", per_unit=1)
    ingest([assets], tmp_path / "whole", pipe, workers=1)
    out = tmp_path / "killed"
    code = (
        "import sys; from bptdata.ingest.stage import ingest; "
        "ingest([sys.argv[1]], sys.argv[2], sys.argv[3], workers=1)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(assets), str(out), str(pipe)],
        cwd=ROOT,
        start_new_session=True,
        stderr=subprocess.DEVNULL,
    )
    markers = out / "_stage" / "_units"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if markers.is_dir() and len(list(markers.glob("[0-9]*.json"))) >= 4:
            break
        time.sleep(0.002)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists(), "the run finished before it was killed"
    assert len(list(markers.glob("[0-9]*.near.parquet"))) >= 4
    ingest([assets], out, pipe, workers=2)  # resumed with another worker count
    assert dataset_bytes(out) == dataset_bytes(tmp_path / "whole")


def test_a_unit_without_its_signatures_runs_again(assets, tmp_path):
    """A finished dataset whose signatures of one unit are gone: that unit is redone (the
    others are not) and the bytes are those of the whole run."""
    pipe = _pipe(tmp_path, "reject")
    out = tmp_path / "lost"
    ingest([assets], out, pipe, workers=1)
    before = dataset_bytes(out)
    (out / "_units" / "00002.near.parquet").unlink()
    m = ingest([assets], out, pipe, workers=1)
    assert m["timings"]["cpu_s"].get("neardup", 0) > 0
    assert (out / "_units" / "00002.near.parquet").is_file()
    assert dataset_bytes(out) == before


def test_corpus_near_duplicates_name_a_kept_row(tmp_path):
    """On a real asset kit with the strict preset (which rejects near-duplicates): every
    near_duplicate names a kept source of its group, and every group is the uid of a kept row."""
    need_shared()
    out = tmp_path / "kit"
    ingest([CORPUS / "artist" / "kenney-platformer-kit"], out, "strict", workers=2)
    kept = {r["uid"]: r for r in iter_records(out, ["uid", "source", "group"])}
    assert all(r["group"] in kept for r in kept.values())
    near = [r for r in read_rejects(out).to_pylist() if r["reason"] == "near_duplicate"]
    assert near, "the kit holds recoloured copies (snow variants)"
    for r in near:
        g = json.loads(r["metrics"])["group"]
        assert g in kept
        label = r["detail"].removeprefix("near-duplicate of ").split(" (kept)")[0]
        assert label in {k["source"] for k in kept.values() if k["group"] == g}


def test_a_committed_unit_whose_groups_moved_is_rewritten(assets, tmp_path):
    """A resume that redoes a unit (a package installed since) may join two groups: a unit
    committed before keeps its rows, and is rewritten with the new groups, its marker's sha256
    that of the new shard."""
    import pyarrow.parquet as pq

    from bptdata.dataset.units import done_units
    from bptdata.ingest.dedup import _regroup, _rewrite_unit
    from bptdata.ingest.neardup import read_signatures

    out = tmp_path / "group"
    ingest([assets], out, _pipe(tmp_path, "group"), workers=1)
    marker = done_units(out)[0]
    shard = out / marker.shard["path"]
    uids = [r.uid for r in read_signatures(out, 0)]
    have = pq.read_table(shard, columns=["group"]).column(0).to_pylist()
    same = {(0, j): g for j, g in enumerate(have)}
    assert _regroup(out, 0, marker, uids, same, {}) is None  # nothing moved: left as it is
    moved = dict(same) | {(0, 1): uids[0]}  # the table joins the chair's group
    job = _regroup(out, 0, marker, uids, moved, {})
    again = _rewrite_unit(out, out / "_stage", 0, job)
    assert pq.read_table(shard, columns=["group"]).column(0).to_pylist() == [uids[0], uids[0]]
    assert done_units(out)[0].shard == again.shard  # intact: a later resume keeps it
    assert pq.read_table(shard, columns=["uid"]).column(0).to_pylist() == uids
