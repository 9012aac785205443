"""The Ray engine: same units, same bytes as the local engine, on a real local Ray instance."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import trimesh

from bptdata.codec import encode
from bptdata.dataset.folder import finalize, prepare_output
from bptdata.dataset.units import Unit, UnitResult, write_unit
from bptdata.quantize import preprocess
from bptdata.record import Reject
from bptdata.run.engine import run_units
from bptdata.schema import MESH_FIELDS, TRIPLE_I16, TRIPLE_I32, triples_column

ray = pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray instance for the whole test session (start-up takes seconds)."""
    from bptdata.run.ray import remove_temp_dir, start_local_ray

    if ray.is_initialized():
        yield ray.get_runtime_context().gcs_address
        return
    tmp = start_local_ray(2)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        remove_temp_dir(tmp)


def tiny_unit(unit: Unit, out: str) -> dict:
    """A miniature stage: each item is a seed -> a transformed primitive, quantized and encoded.

    Seeds divisible by 5 are rejected with a reason, like a real stage's filter.
    """
    verts, faces, tokens, rejects, sources = [], [], [], [], []
    for seed in unit.items:
        rng = np.random.default_rng(seed)
        if seed % 5 == 0:
            rejects.append(Reject(f"s{seed}", "filter", "fifth"))
            continue
        mesh = (
            trimesh.creation.box(extents=rng.uniform(0.2, 2.0, 3))
            if seed % 2
            else (
                trimesh.creation.cylinder(radius=rng.uniform(0.2, 1), height=1.0, sections=7 + seed)
            )
        )
        mesh.apply_translation(rng.normal(size=3))
        q = preprocess(mesh.vertices, mesh.faces)
        verts.append(q.vertices)
        faces.append(q.faces)
        tokens.append(encode(q.vertices, q.faces).astype(np.int16))
        sources.append(f"s{seed}")
    table = None
    if sources:
        table = pa.Table.from_arrays(
            [
                pa.array(sources),
                pa.array(sources),
                pa.array([0] * len(sources), pa.int32()),
                triples_column(verts, TRIPLE_I16),
                triples_column(faces, TRIPLE_I32),
                pa.array([len(v) for v in verts], pa.int32()),
                pa.array([len(f) for f in faces], pa.int32()),
                pa.array([t.tolist() for t in tokens], pa.list_(pa.int16())),
            ],
            schema=pa.schema([*MESH_FIELDS, pa.field("tokens", pa.list_(pa.int16()))]),
        )
    res = UnitResult(table, rejects, discovered=len(unit.items))
    return write_unit(out, unit.index, res)


def failing_unit(unit: Unit, out: str) -> dict:
    if unit.index == 2:
        raise ValueError(f"unit {unit.index}: bad input file x.obj")
    return tiny_unit(unit, out)


def _abort() -> None:
    import os

    os.abort()


def _hang() -> None:
    import time

    time.sleep(60)


def sandboxed_unit(unit: Unit) -> dict:
    """What ingest does per file inside a task: a supervised child that may crash or hang."""
    from bptdata.run.sandbox import get_sandbox

    box = get_sandbox()
    fns = {"abort": _abort, "hang": _hang, "ok": int}
    return {"status": [box.call(fns[item], (), 2.0).status for item in unit.items]}


def run_tiny(out: Path, engine: str, workers: int, fn=tiny_unit) -> dict:
    units = [Unit(i, list(range(i * 4, i * 4 + 4))) for i in range(5)]
    prepare_output(out, {"stage": "tiny"})
    markers = run_units(fn, units, (str(out),), workers=workers, engine=engine)
    assert [m.unit for m in markers] == list(range(5))
    return finalize(out, {"kind": "tiny"}, len(units))


def folder_bytes(path: Path) -> dict[str, bytes]:
    """Every file of a finished dataset folder (shards, rejects, manifest, unit markers)."""
    return {
        str(p.relative_to(path)): p.read_bytes()
        for p in sorted(path.rglob("*"))
        if p.is_file() and p.name != "run.json"
    }


def test_ray_and_local_give_identical_bytes(tmp_path, ray_session):
    run_tiny(tmp_path / "local", "local", 2)
    manifest = run_tiny(tmp_path / "ray", "ray", 2)
    local, remote = folder_bytes(tmp_path / "local"), folder_bytes(tmp_path / "ray")
    assert sorted(local) == sorted(remote)
    assert local == remote
    assert manifest["counts"] == {
        "discovered": 20,
        "kept": 16,
        "rejected": 4,
        "reasons": {"fifth": 4},
    }
    assert len(manifest["shards"]) == 5


def ray_in_worker(unit: Unit) -> dict:
    return {"ray": bool(sys.modules.get("ray") and sys.modules["ray"].is_initialized())}


def test_local_workers_do_not_inherit_a_started_ray(ray_session):
    # forked from a process that started Ray, a worker crashes now and then when a garbage
    # collection tears down its copy of Ray's client (SIGSEGV in grpc): the local engine spawns
    assert ray.is_initialized()
    units = [Unit(i, [i]) for i in range(2)]
    assert run_units(ray_in_worker, units, workers=2) == [{"ray": False}] * 2


def test_ray_one_worker_and_resume_skip(tmp_path, ray_session):
    m1 = run_tiny(tmp_path / "a", "ray", 1)
    m2 = run_tiny(tmp_path / "b", "local", 1)
    assert json.dumps(m1, sort_keys=True) == json.dumps(m2, sort_keys=True)


def test_ray_unit_error_keeps_its_type_and_message(tmp_path, ray_session):
    with pytest.raises(ValueError, match="bad input file x.obj"):
        run_tiny(tmp_path / "f", "ray", 2, fn=failing_unit)
    # the other units' files are complete, so a resume has less to do
    done = sorted((tmp_path / "f" / "_units").glob("[0-9]*.json"))
    assert 1 <= len(done) <= 4


def test_ray_address_while_connected_is_refused(ray_session):
    from bptdata.run.ray import run_units_ray

    with pytest.raises(RuntimeError, match="already connected"):
        list(run_units_ray(tiny_unit, [], (), workers=1, address="127.0.0.1:1"))


_SCRIPT = textwrap.dedent(
    """
    import os, sys, json, glob
    sys.path.insert(0, {root!r})
    import ray
    from bptdata.run.engine import run_units
    from bptdata.dataset.folder import prepare_output, finalize
    from bptdata.dataset.units import Unit
    from tests.run.test_ray_engine import tiny_unit
    out, address = sys.argv[1], (sys.argv[2] if len(sys.argv) > 2 else None)
    before = set(glob.glob("/tmp/bptray-*"))
    units = [Unit(i, list(range(i * 4, i * 4 + 4))) for i in range(5)]
    prepare_output(out, {{"stage": "tiny"}})
    run_units(tiny_unit, units, (out,), workers=2, engine="ray", address=address)
    finalize(out, {{"kind": "tiny"}}, 5)
    print(json.dumps({{"initialized": ray.is_initialized(),
                      "leftover": sorted(set(glob.glob("/tmp/bptray-*")) - before)}}))
    """
)


def _run_script(tmp_path: Path, out: Path, *extra: str) -> dict:
    script = tmp_path / "drive.py"
    script.write_text(_SCRIPT.format(root=str(ROOT)))
    proc = subprocess.run(
        [sys.executable, str(script), str(out), *extra],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_ray_connects_to_a_running_cluster_and_starts_its_own(tmp_path, ray_session):
    """A fresh process: with an address it joins the running instance; without one it starts
    (and afterwards stops and removes) its own. Both give the local engine's bytes."""
    run_tiny(tmp_path / "local", "local", 1)
    want = folder_bytes(tmp_path / "local")
    joined = _run_script(tmp_path, tmp_path / "joined", ray_session)
    assert joined == {"initialized": False, "leftover": []}
    assert folder_bytes(tmp_path / "joined") == want
    own = _run_script(tmp_path, tmp_path / "own")
    assert own == {"initialized": False, "leftover": []}
    assert folder_bytes(tmp_path / "own") == want


def _dataset_files(d: Path) -> dict[str, bytes]:
    """A finished dataset's files (shards, rejects, manifest); unit markers hold timings."""
    files = (p for p in sorted(d.rglob("*")) if p.is_file() and "_units" not in p.parts)
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in files}


def test_tokenize_ray_equals_local(tmp_path, ray_session):
    from bptdata.tokenize import tokenize_dataset

    from ..mesh_fixtures import synthetic_dataset

    meshes = synthetic_dataset(tmp_path / "meshes", 12, shard_rows=4)
    kw = dict(max_len=300, num_points=256, shard_rows=3)
    local = tokenize_dataset(meshes, tmp_path / "local", workers=2, **kw)
    remote = tokenize_dataset(meshes, tmp_path / "ray", workers=2, engine="ray", **kw)
    assert local["counts"] == remote["counts"] and local["counts"]["kept"] > 0
    assert local["counts"]["rejected"] > 0  # too_long rows take the reject path too
    assert _dataset_files(tmp_path / "local") == _dataset_files(tmp_path / "ray")


def _corpus_subset(dst: Path) -> Path:
    """A handful of ../shared/corpus files (small artist assets, a scan, hostile and edge files),
    copied so the subset is its own input root."""
    import csv
    import shutil

    from ..conftest import CORPUS, need_shared

    need_shared()
    with open(CORPUS / "labels.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    artist = sorted(
        (r["path"] for r in rows if r["kind"] == "artist"),
        key=lambda p: (CORPUS / p).stat().st_size,
    )[:8]
    others = [
        "scan/decimated-knight.off",
        "edge/hostile/random-bytes.obj",
        "edge/hostile/truncated.glb",
        "edge/trimesh/tet.ply",
    ]
    for rel in artist + [p for p in others if (CORPUS / p).exists()]:
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(CORPUS / rel, dst / rel)
    return dst


@pytest.mark.slow
def test_ingest_and_tokenize_ray_equal_local_on_a_corpus_subset(tmp_path, ray_session):
    ingest = pytest.importorskip("bptdata.ingest.stage")
    from bptdata.tokenize import tokenize_dataset

    src = _corpus_subset(tmp_path / "src")
    local = ingest.ingest([src], tmp_path / "m-local", workers=2)
    remote = ingest.ingest([src], tmp_path / "m-ray", workers=2, engine="ray")
    c = local["counts"]
    assert c == remote["counts"] and c["kept"] >= 6 and c["rejected"] >= 3
    assert _dataset_files(tmp_path / "m-local") == _dataset_files(tmp_path / "m-ray")

    kw = dict(num_points=2048, shard_rows=3)
    t_local = tokenize_dataset(tmp_path / "m-local", tmp_path / "t-local", workers=2, **kw)
    t_ray = tokenize_dataset(
        tmp_path / "m-local", tmp_path / "t-ray", workers=2, engine="ray", **kw
    )
    assert t_local["counts"] == t_ray["counts"] and t_local["counts"]["kept"] == c["kept"]
    assert _dataset_files(tmp_path / "t-local") == _dataset_files(tmp_path / "t-ray")


@pytest.mark.slow
def test_ray_joins_a_cluster_started_with_ray_start(tmp_path, ray_session):
    """The cluster recipe of docs/ray.md on one machine: `ray start --head`, then a driver process
    with --address (and no RAY_AUTH_MODE of its own) runs the units there."""
    import os
    import signal
    import socket
    import tempfile
    import time

    from bptdata.run.ray import remove_temp_dir

    run_tiny(tmp_path / "local", "local", 1)
    env = {k: v for k, v in os.environ.items() if k != "RAY_AUTH_MODE"}
    ray_bin = Path(sys.executable).with_name("ray")
    temp = tempfile.mkdtemp(prefix="bptray-")  # short: Ray's socket paths are length-limited
    log = open(tmp_path / "head.log", "w+")
    with socket.socket() as sock:  # a free port: on loopback Ray prints no join command
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    head = subprocess.Popen(
        [
            str(ray_bin),
            "start",
            "--head",
            "--block",
            "--port",
            str(port),
            "--num-cpus",
            "2",
            "--include-dashboard",
            "false",
            "--disable-usage-stats",
            "--temp-dir",
            temp,
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60
        started = False
        while not started and time.monotonic() < deadline and head.poll() is None:
            time.sleep(0.5)
            started = "Ray runtime started" in (tmp_path / "head.log").read_text()
        assert started, (tmp_path / "head.log").read_text()[-2000:]
        address = f"127.0.0.1:{port}"
        script = tmp_path / "drive.py"
        script.write_text(_SCRIPT.format(root=str(ROOT)))
        proc = subprocess.run(
            [sys.executable, str(script), str(tmp_path / "joined"), address],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=ROOT,
            env=env,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert folder_bytes(tmp_path / "joined") == folder_bytes(tmp_path / "local")
    finally:
        head.terminate()  # `ray start --block` stops the Ray processes it started
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=10)
        log.close()
        remove_temp_dir(temp)
    assert not os.path.exists(temp)


def test_a_crashing_or_hanging_file_costs_one_file_under_ray(ray_session):
    """Ingest's sandbox child works inside a Ray task: abort -> crashed, hang -> timeout."""
    from bptdata.run.ray import run_units_ray

    units = [Unit(0, ["ok", "abort", "ok"]), Unit(1, ["hang", "ok"])]
    got = {u.index: m for u, m in run_units_ray(sandboxed_unit, units, (), workers=2)}
    # the call after a crash or a timeout gets a fresh child
    assert got == {0: {"status": ["ok", "crashed", "ok"]}, 1: {"status": ["timeout", "ok"]}}


def test_ray_keeps_the_commands_sigterm_handler():
    """``ray.init`` replaced the CLI's SIGTERM handler (stop, say how to resume, exit 143) with
    its own (a dump, exit 15)."""
    code = textwrap.dedent(
        """
        import signal, ray
        from bptdata.run.ray import remove_temp_dir, start_local_ray
        def mine(signum, frame):
            raise KeyboardInterrupt
        signal.signal(signal.SIGTERM, mine)
        tmp = start_local_ray(1)
        print(signal.getsignal(signal.SIGTERM) is mine, flush=True)
        ray.shutdown()
        remove_temp_dir(tmp)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.stdout.split() == ["True"], out.stderr[-3000:]
