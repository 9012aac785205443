"""Safe loading: nothing outside the input is opened, and crashes and hangs cost one file."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import trimesh

from bptdata.dataset import iter_records, read_rejects
from bptdata.ingest.config import load_pipeline
from bptdata.ingest.pool import ingest_pool
from bptdata.ingest.stage import ingest
from bptdata.record import MeshRecord
from bptdata.run.sandbox import Sandbox

from ..conftest import CORPUS, ROOT, need_shared

GLTF_OUT = {
    "asset": {"version": "2.0"},
    "buffers": [{"uri": "../secret/buffer.bin", "byteLength": 36}],
    "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}],
    "accessors": [
        {
            "bufferView": 0,
            "componentType": 5126,
            "count": 3,
            "type": "VEC3",
            "max": [1, 1, 1],
            "min": [0, 0, 0],
        }
    ],
    "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
    "nodes": [{"mesh": 0}],
    "scenes": [{"nodes": [0]}],
    "scene": 0,
}


def hostile_tree(base):
    """An input folder full of traps, next to a ``secret`` folder that must never be read."""
    secret = base / "secret"
    secret.mkdir()
    tri = np.array([0, 0, 0, 1, 0, 0, 0, 1, 0], dtype="<f4").tobytes()
    (secret / "buffer.bin").write_bytes(tri)
    (secret / "materials.mtl").write_text("newmtl m\nKd 1 0 0\n")
    trimesh.creation.box().export(secret / "outside.obj")
    root = base / "input"
    root.mkdir()
    (root / "climb.gltf").write_text(json.dumps(GLTF_OUT))
    (root / "mtl-climb.obj").write_text(
        "mtllib ../secret/materials.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
        "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
    )
    os.symlink("loop-b.obj", root / "loop-a.obj")
    os.symlink("loop-a.obj", root / "loop-b.obj")
    os.symlink(secret / "outside.obj", root / "link-out.obj")
    os.symlink("/etc/passwd", root / "passwd.obj")
    os.symlink(secret, root / "linked-folder")
    os.symlink("missing.obj", root / "dangling.obj")
    os.mkfifo(root / "fifo.obj")  # opening it would block forever
    (root / "folder.glb").mkdir()
    trimesh.creation.box().export(root / "inside.obj")
    return root, secret


AUDIT = textwrap.dedent(
    """
    import os, sys
    log = os.open(sys.argv[3], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)

    def hook(event, args):
        if event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
            path = os.fsdecode(args[0])
            os.write(log, (str(os.getpid()) + "\\t" + os.path.abspath(path) + "\\n").encode())

    sys.addaudithook(hook)  # inherited by the forked sandbox children
    from bptdata.ingest.stage import ingest
    roots = sys.argv[1].split(os.pathsep)
    ingest(roots, sys.argv[2], "default", workers=2)
    """
)


def test_no_file_outside_the_input_is_opened(tmp_path):
    need_shared()
    root, secret = hostile_tree(tmp_path)
    hostile = CORPUS / "edge" / "hostile"
    out = tmp_path / "out"
    log = tmp_path / "open.log"
    script = tmp_path / "audit.py"
    script.write_text(AUDIT)
    roots = os.pathsep.join([str(root), str(hostile)])
    subprocess.run(
        [sys.executable, str(script), roots, str(out), str(log)], cwd=ROOT, check=True, timeout=120
    )
    opened = [line.split("\t", 1) for line in log.read_text().splitlines()]
    assert len({pid for pid, _ in opened}) >= 3  # main and both sandbox children audited
    allowed = [
        str(root),
        os.path.realpath(hostile),
        str(hostile),
        str(out),
        sys.prefix,
        sys.base_prefix,
        os.path.realpath(sys.base_prefix),
        str(ROOT),
        "/dev/",
        "/proc/",
        "/sys/",
        "/usr/lib",
        "/usr/share",
        "/etc/ld.so",
    ]
    paths = {p for _, p in opened}
    outside = [p for p in paths if not any(p.startswith(a) for a in allowed)]
    assert outside == []
    assert not any(p.startswith(str(secret)) for p in paths)
    assert "/etc/passwd" not in paths and os.path.realpath("/etc/passwd") not in paths
    # the input files themselves were opened (the hook sees the children's opens)
    assert str(root / "inside.obj") in paths
    rejects = {r["source"]: r["reason"] for r in read_rejects(out).to_pylist()}
    assert rejects["climb.gltf"] == "unsafe_reference"
    assert rejects["mtl-climb.obj"] == "unsafe_reference"
    assert rejects["loop-a.obj"] == rejects["loop-b.obj"] == "symlink_loop"
    assert rejects["link-out.obj"] == rejects["passwd.obj"] == "unsafe_reference"
    assert rejects["linked-folder"] == "unsafe_reference"
    assert rejects["dangling.obj"] == "broken_symlink"
    assert rejects["fifo.obj"] == "not_a_file"
    assert rejects["folder.glb"] == "not_a_file"
    kept = {r["source"] for r in iter_records(out, ["source"])}
    assert "inside.obj" in kept


def test_unsafe_reference_drop_keeps_geometry(tmp_path):
    root, _ = hostile_tree(tmp_path)
    pipe = tmp_path / "drop.toml"
    pipe.write_text('[load]\nunsafe_reference = "drop"\n[dedup]\nenabled = false\n')
    out = tmp_path / "out"
    ingest([root], out, pipe)
    rows = {r["source"]: r for r in iter_records(out, ["source", "refused_references"])}
    assert rows["mtl-climb.obj"]["refused_references"] == 1
    assert rows["inside.obj"]["refused_references"] == 0
    rejects = {r["source"]: r["reason"] for r in read_rejects(out).to_pylist()}
    assert rejects["climb.gltf"] == "unsafe_reference"  # no geometry without its buffer


def test_timeout_costs_one_file_each(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    big = trimesh.creation.icosphere(subdivisions=6)  # 81920 faces: well over 20 ms of work
    for i in range(2):
        big.export(root / f"sphere{i}.ply")
    (root / "notes.txt").write_text("not a mesh")
    pipe = tmp_path / "fast.toml"
    pipe.write_text("[load]\ntimeout_s = 0.02\n")
    start = time.monotonic()
    m = ingest([root], tmp_path / "out", pipe)
    assert time.monotonic() - start < 30
    assert m["counts"]["reasons"] == {"timeout": 2, "unsupported_format": 1}
    details = read_rejects(tmp_path / "out").column("detail").to_pylist()
    assert sum("child killed" in d for d in details) == 2


def test_too_many_faces_from_the_header(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    trimesh.creation.icosphere(subdivisions=3).export(root / "big.stl")  # binary, 1280 faces
    trimesh.creation.icosphere(subdivisions=3).export(root / "big.ply")
    pipe = tmp_path / "small.toml"
    pipe.write_text("[load]\nmax_faces = 1000\n")
    ingest([root], tmp_path / "out", pipe)
    rej = read_rejects(tmp_path / "out").to_pylist()
    assert {r["reason"] for r in rej} == {"too_many_faces"}
    assert all("header declares 1280" in r["detail"] for r in rej)


def test_archive_bomb_refused_before_it_unpacks(tmp_path):
    """An archive under ``load.max_file_bytes`` that unpacks to more is ``too_large_file``."""
    import zipfile

    root = tmp_path / "in"
    root.mkdir()
    obj = trimesh.creation.box().export(file_type="obj") + "#" * 200_000 + "\n"
    with zipfile.ZipFile(root / "bomb.zip", "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("a.obj", obj)
    pipe = tmp_path / "small.toml"
    pipe.write_text("[load]\nmax_file_bytes = 100000\n")
    m = ingest([root], tmp_path / "out", pipe)
    assert m["counts"]["reasons"] == {"too_large_file": 1}
    (rej,) = read_rejects(tmp_path / "out").to_pylist()
    assert (rej["stage"], rej["detail"]) == (
        "load",
        f"the archive unpacks to at least {len(obj)} bytes > 100000",
    )


def _abort():
    os.abort()


def _sleep(seconds):
    time.sleep(seconds)
    return "woke"


def _fail():
    raise ValueError("bad input")


def _add(a, b):
    return a + b


def test_sandbox_survives_crash_hang_and_error():
    box = Sandbox()
    try:
        assert box.call(_add, (2, 3), 10).value == 5
        crash = box.call(_abort, (), 10)
        assert crash.status == "crashed" and "SIGABRT" in crash.detail
        assert box.call(_add, (1, 1), 10).value == 2  # a fresh child took over
        start = time.monotonic()
        hang = box.call(_sleep, (60,), 0.5)
        assert hang.status == "timeout" and time.monotonic() - start < 10
        assert box.call(_sleep, (0,), 10).value == "woke"
        err = box.call(_fail, (), 10)
        assert err.status == "error" and "ValueError: bad input" in err.detail
        assert box.restarts == 2
    finally:
        box.close()


def test_a_child_starts_beside_a_siblings_stale_pipe_number():
    """A sibling's pipe end whose number was closed and then reused by the new child's own pipe
    (the state a fork from another thread could see): the child must not close it again."""
    a, b = Sandbox(), Sandbox()
    try:
        assert a.call(_add, (1, 1), 10).value == 2
        stale = a._conn.fileno()
        os.close(stale)  # behind the Connection's back: it still holds the number
        assert b.call(_add, (2, 3), 10).value == 5  # its pipe likely took that number
        assert b.call(_add, (3, 4), 10).value == 7
    finally:
        a._conn._handle = None  # it is b's descriptor now: not a's to close
        a._proc.kill()
        a._proc.join(5)
        a._proc = a._conn = None
        b.close()


def test_pipe_ends_close_under_the_fork_lock(monkeypatch):
    """No fork can come between closing a child's pipe end and forgetting its number."""
    import threading
    from multiprocessing.connection import Connection

    from bptdata.run import sandbox as S

    held = []
    real_close = Connection.close

    def free_elsewhere() -> bool:  # can another thread take the fork lock now?
        got = []

        def probe():
            if S._START_LOCK.acquire(blocking=False):
                S._START_LOCK.release()
                got.append(True)

        t = threading.Thread(target=probe)
        t.start()
        t.join()
        return bool(got)

    def close(self):
        held.append(not free_elsewhere())
        real_close(self)

    box = Sandbox()
    assert box.call(_add, (1, 1), 10).value == 2
    monkeypatch.setattr(Connection, "close", close)
    assert box.call(_abort, (), 10).status == "crashed"  # the crash closes the old pipe
    box.close()
    assert held and all(held)


def test_sandbox_memory_limit():
    box = Sandbox(max_memory_mb=1024)
    try:
        out = box.call(np.ones, ((4096, 1024, 1024),), 30)  # 32 GiB
        assert out.status in ("error", "crashed")
        assert box.call(_add, (1, 2), 10).value == 3
    finally:
        box.close()


def _greedy_on_huge(path, cfg, root=None, timer=None):
    """A per-file step that wants 32 GiB for one input (a real allocation under RLIMIT_AS)."""
    from bptdata.ingest.process import process_file

    if "huge" in os.path.basename(path):
        np.ones((4096, 1024, 1024))
    return process_file(path, cfg, root, timer)


def test_memory_exhaustion_costs_one_file(tmp_path):
    from bptdata.dataset.units import Unit
    from bptdata.ingest.discover import Entry
    from bptdata.ingest.stage import ingest_unit

    root = tmp_path / "in"
    root.mkdir()
    for k, name in enumerate(["a.obj", "huge.obj", "c.obj"]):  # three different meshes
        trimesh.creation.box(extents=[1, 2 + k, 2]).export(root / name)
    pipe = tmp_path / "tight.toml"
    pipe.write_text("[load]\nmax_memory_mb = 512\n")
    unit = Unit(0, [Entry(0, name) for name in ["a.obj", "huge.obj", "c.obj"]])
    cfg = load_pipeline(pipe)
    marker = ingest_unit(unit, str(tmp_path / "stage"), [str(root)], cfg, _greedy_on_huge).marker
    assert marker.kept == 2 and marker.reasons == {"out_of_memory": 1}
    rej = json.loads((tmp_path / "stage" / "_units" / "00000.json").read_text())["rejects"]
    assert rej[0]["source"] == "huge.obj" and "MemoryError" in rej[0]["detail"]


def _abort_on_bad(path, cfg, root=None, timer=None):
    """A per-file step whose native code dies on one input (a real SIGABRT in the child)."""
    from bptdata.ingest.process import process_file

    if "bad" in os.path.basename(path):
        os.abort()
    return process_file(path, cfg, root, timer)


def test_native_crash_costs_one_file(tmp_path):
    from bptdata.dataset.units import Unit
    from bptdata.ingest.config import load_pipeline
    from bptdata.ingest.discover import Entry
    from bptdata.ingest.stage import ingest_unit

    root = tmp_path / "in"
    root.mkdir()
    for k, name in enumerate(["a.obj", "bad.obj", "c.obj"]):  # three different meshes
        trimesh.creation.box(extents=[1, 2 + k, 2]).export(root / name)
    unit = Unit(0, [Entry(0, name) for name in ["a.obj", "bad.obj", "c.obj"]])
    staged = ingest_unit(unit, str(tmp_path / "stage"), [str(root)], load_pipeline(), _abort_on_bad)
    assert staged.marker.kept == 2 and staged.marker.reasons == {"crashed": 1}
    rej = json.loads((tmp_path / "stage" / "_units" / "00000.json").read_text())["rejects"]
    assert rej[0]["source"] == "bad.obj" and "SIGABRT" in rej[0]["detail"]


def test_sandbox_child_exits_with_its_parent(tmp_path):
    code = textwrap.dedent(
        """
        import os, sys, time
        from bptdata.run.sandbox import Sandbox
        box = Sandbox()
        print(box.call(os.getpid, (), 30).value, flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE)
    child = int(proc.stdout.readline())
    box = Sandbox()
    try:  # a closed sandbox's child sees EOF and is gone at once, not after close's 1 s wait
        box.call(os.getpid, (), 30)
        start = time.monotonic()
        box.close()
        assert time.monotonic() - start < 0.9
    finally:
        box.close()
    proc.kill()  # SIGKILL: no atexit in the parent, the child must see the pipe close
    proc.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(child, 9)
        raise AssertionError("sandbox child outlived its parent")


def test_ctrl_c_stops_units_in_flight(tmp_path):
    """SIGINT during a 2-worker ingest: the run ends at once, not when its units would finish.

    Each unit's work sleeps 60 s in its sandbox child; Ctrl-C must kill the children in
    flight (no retry, no new child) and raise KeyboardInterrupt within seconds.
    """
    root = tmp_path / "in"
    root.mkdir()
    for k in range(4):
        trimesh.creation.box(extents=[1, 2 + k, 2]).export(root / f"m{k}.obj")
    code = textwrap.dedent(
        f"""
        import os, sys, time
        from bptdata.ingest import stage as I
        from bptdata.dataset.units import Unit
        from bptdata.ingest.discover import Entry
        from bptdata.run.engine import run_units
        from bptdata.ingest.config import load_pipeline
        from bptdata.ingest.pool import ingest_pool
        from bptdata.run.sandbox import close_pool
        from tests.ingest.test_ingest_safety import _sleep_then_process

        cfg = load_pipeline()
        pool = ingest_pool(cfg, "ctrl-c")
        units = [Unit(k, [Entry(0, f"m{{k}}.obj")]) for k in range(4)]
        args = ({str(tmp_path / "stage")!r}, [{str(root)!r}], cfg, _sleep_then_process,
                "ctrl-c")
        print("started", flush=True)
        pids = []
        try:
            run_units(I.ingest_unit, units, args, workers=2, threads=True, on_abort=pool.stop)
        except KeyboardInterrupt:
            pids = [b._proc.pid for b in pool._all if b._proc is not None]
            close_pool(pool)
            print("interrupted", flush=True)
        for pid in pids:  # every child is gone
            try:
                os.waitpid(pid, os.WNOHANG)
                os.kill(pid, 0)
                print("alive", pid, flush=True)
            except (ProcessLookupError, ChildProcessError):
                pass
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "started"
    time.sleep(2.0)  # the children are asleep in their first file
    start = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert time.monotonic() - start < 10, "Ctrl-C waited for the units in flight"
    assert out.split() == ["interrupted"], out


def _sleep_then_process(path, cfg, root=None, timer=None):
    """A per-file step that takes a minute (run in a sandbox child)."""
    from bptdata.ingest.process import process_file

    time.sleep(60)
    return process_file(path, cfg, root, timer)


def test_memory_limit_costs_files_not_the_run(tmp_path):
    """A small load.max_memory_mb limits each file, not the unit's own write or the commit.

    The limit is per file (beyond what the child holds when the file starts), so the outcome is
    the same for any worker count; with it applied to the whole child the write of a unit and
    pyarrow itself ran out of memory and failed the run.
    """
    need_shared()
    src = tmp_path / "in"
    shutil.copytree(CORPUS / "artist" / "kenney-platformer-kit", src / "kit")
    pipe = tmp_path / "tight.toml"
    pipe.write_text("[load]\nmax_memory_mb = 128\n[discover]\nfiles_per_unit = 8\n")
    outs = {}
    for w in (1, 2):
        m = ingest([src], tmp_path / f"out{w}", pipe, workers=w)
        assert m["counts"]["kept"] + m["counts"]["rejected"] == m["counts"]["discovered"]
        outs[w] = {p.name: p.read_bytes() for p in sorted((tmp_path / f"out{w}").glob("*.*"))}
    assert outs[1] == outs[2]


def test_a_slow_unit_write_is_not_a_timeout(tmp_path, monkeypatch):
    """load.timeout_s is a budget per file; writing the unit may take longer (up to
    bptdata.ingest.pool.write_timeout)."""
    from bptdata.dataset.units import Unit
    from bptdata.ingest import stage as I
    from bptdata.ingest.discover import Entry
    from bptdata.run.sandbox import close_pool

    root = tmp_path / "in"
    root.mkdir()
    for k in range(2):
        trimesh.creation.box(extents=[1, 2 + k, 2]).export(root / f"m{k}.obj")
    slow_write = I.write_unit

    def write_unit(*args, **kwargs):  # the child is forked after this patch: it has it
        time.sleep(1.5)
        return slow_write(*args, **kwargs)

    monkeypatch.setattr(I, "write_unit", write_unit)
    pipe = tmp_path / "fast.toml"
    pipe.write_text("[load]\ntimeout_s = 0.5\n")
    cfg = load_pipeline(pipe)
    pool = ingest_pool(cfg, "slow-write")
    try:
        unit = Unit(0, [Entry(0, f"m{k}.obj") for k in range(2)])
        marker = I.ingest_unit(unit, str(tmp_path / "stage"), [str(root)], cfg, run="slow-write")
        assert marker.marker.kept == 2
    finally:
        close_pool(pool)


def test_two_ingests_at_once_in_one_process(tmp_path):
    """Each ingest() has its own sandbox pool: one finishing does not close the other's."""
    import threading

    roots = []
    for r in range(2):
        root = tmp_path / f"in{r}"
        root.mkdir()
        for k in range(12):
            trimesh.creation.box(extents=[1, 2 + k, 2 + r]).export(root / f"m{k}.obj")
        roots.append(root)
    pipe = tmp_path / "small.toml"
    pipe.write_text("[discover]\nfiles_per_unit = 2\n")
    errors = []

    def run(r, out):
        try:
            ingest([roots[r]], out, pipe, workers=2)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(repr(exc))

    threads = [threading.Thread(target=run, args=(r, tmp_path / f"both{r}")) for r in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors
    for r in range(2):  # the same bytes as a run alone
        ingest([roots[r]], tmp_path / f"alone{r}", pipe, workers=1)
        for name in ["rejects/rejects.parquet", "manifest.json", "data/shard-00000.parquet"]:
            both = (tmp_path / f"both{r}" / name).read_bytes()
            assert both == (tmp_path / f"alone{r}" / name).read_bytes(), name


def _run_py(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **env},
    )


def test_child_output_follows_the_parents_streams(tmp_path):
    """A child remakes only the process's own stdout/stderr (for the fork-lock hazard):
    Python-level redirection, a closed descriptor and the encoding are the parent's."""
    log = tmp_path / "log.txt"
    redirected = _run_py(
        f"""
        import sys
        from bptdata.run.sandbox import Sandbox
        sys.stdout = open({str(log)!r}, "w")
        Sandbox().call(print, ("from the child",), 30)
        # there when the call returns, not when the child exits (which the parent's exit
        # may cut short)
        assert open({str(log)!r}).read() == "from the child\\n"
        """
    )
    assert redirected.returncode == 0, redirected.stderr
    assert redirected.stdout == "" and log.read_text() == "from the child\n"
    other = tmp_path / "other.txt"
    closed = subprocess.run(  # fd 1 closed: the next file opened takes its number
        [
            sys.executable,
            "-c",
            f"f = open({str(other)!r}, 'w')\n"
            "from bptdata.run.sandbox import Sandbox\n"
            "Sandbox().call(print, ('from the child',), 30)\n"
            "f.write('parent\\n'); f.close()\n",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        timeout=60,
        pass_fds=(),
        preexec_fn=lambda: os.close(1),
    )
    assert closed.returncode == 0, closed.stderr
    assert other.read_text() == "parent\n"
    encoded = _run_py(
        """
        from bptdata.run.sandbox import Sandbox
        out = Sandbox().call(print, ("caf\\u00e9",), 30)
        assert out.status == "ok", out
        """,
        PYTHONIOENCODING="utf-8",
        LC_ALL="C",
        PYTHONUTF8="0",
        PYTHONCOERCECLOCALE="0",
    )
    assert encoded.returncode == 0, encoded.stderr
    assert encoded.stdout == "caf\u00e9\n"


def test_address_space_survives_a_stale_descriptor():
    from bptdata.run import child as S

    assert S._address_space() > 10 << 20
    os.close(S._STATM[1])
    with open(__file__, "rb") as fh:  # likely takes the closed descriptor's number
        assert S._address_space() > 10 << 20, fh.fileno()


def test_a_childs_start_is_not_a_files_timeout(tmp_path, monkeypatch):
    """The child's start-up (forking, importing its native modules) happens before the first
    file's clock starts: a child whose imports take 1 s still processes a file under a 0.5 s
    timeout_s."""
    from bptdata.dataset.units import Unit
    from bptdata.ingest import pool as P
    from bptdata.ingest import stage as I
    from bptdata.ingest.discover import Entry
    from bptdata.run.sandbox import close_pool

    (tmp_path / "slow_native_module.py").write_text("import time\ntime.sleep(1.0)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(P, "preload", lambda cfg: ("slow_native_module",))
    root = tmp_path / "in"
    root.mkdir()
    trimesh.creation.box().export(root / "box.obj")
    pipe = tmp_path / "tight.toml"
    pipe.write_text("[load]\ntimeout_s = 0.5\n")
    cfg = load_pipeline(pipe)
    pool = ingest_pool(cfg, "tight-start")
    try:
        unit = Unit(0, [Entry(0, "box.obj")])
        marker = I.ingest_unit(unit, str(tmp_path / "stage"), [str(root)], cfg, run="tight-start")
        assert marker.marker.kept == 1
    finally:
        close_pool(pool)


def test_the_fork_lock_is_reentrant():
    """A pipe closed inside a child's start, in the same thread (a collected generator of
    Sandbox.map closing its child), must not deadlock on the fork lock."""
    import multiprocessing as mp
    import threading

    from bptdata.run import sandbox as S

    a, b = mp.Pipe()
    done = threading.Event()

    def nested():
        with S._START_LOCK:
            S._close_conn(a)
        done.set()

    t = threading.Thread(target=nested, daemon=True)
    t.start()
    t.join(5)
    b.close()
    assert done.is_set()


def test_a_file_replaced_since_it_was_listed_is_checked_again(tmp_path):
    """Between discovery and loading a file may change: a symlink out swapped in is refused
    and never opened, a FIFO is ``not_a_file`` at once (it blocked until the timeout), a file
    grown past the limit ``too_large_file`` read no further than it (it was read whole), an
    emptied one ``empty_file``; a symlink inside the root still loads."""
    import stat as stat_mod

    from bptdata.ingest.process import process_file

    root = tmp_path / "in"
    root.mkdir()
    secret = tmp_path / "secret.obj"
    trimesh.creation.cylinder(1, 3).export(secret)
    box = trimesh.creation.box().export(file_type="obj")
    (root / "real.obj").write_text(box)
    os.symlink(secret, root / "swapped.obj")
    os.symlink("real.obj", root / "inside.obj")
    os.mkfifo(root / "fifo.obj")
    (root / "big.obj").write_text(box + "#" * 10_000)
    (root / "empty.obj").write_bytes(b"")
    cfg = load_pipeline()
    small = dataclasses.replace(cfg, load=dataclasses.replace(cfg.load, max_file_bytes=5000))

    def outcome(name, c=cfg):
        res = process_file(str(root / name), c, str(root))
        return "keep" if isinstance(res, MeshRecord) else res.reason

    assert outcome("swapped.obj") == "unsafe_reference"
    code = textwrap.dedent(  # and the file outside was never opened (an audit hook sees)
        f"""
        import os, sys
        from bptdata.ingest.process import process_file
        from bptdata.ingest.config import load_pipeline
        opened = []
        sys.addaudithook(lambda e, a: e == "open" and opened.append(str(a[0])))
        res = process_file({str(root / "swapped.obj")!r}, load_pipeline(), {str(root)!r})
        print(res.reason, any("secret" in p for p in opened))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.stdout.split() == ["unsafe_reference", "False"], out.stderr
    assert outcome("inside.obj") == outcome("real.obj") == "keep"
    start = time.monotonic()
    assert outcome("fifo.obj") == "not_a_file"
    assert time.monotonic() - start < 5 and stat_mod.S_ISFIFO(os.stat(root / "fifo.obj").st_mode)
    assert outcome("big.obj", small) == "too_large_file"
    assert outcome("empty.obj") == "empty_file"
