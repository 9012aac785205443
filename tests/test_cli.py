"""CLI behaviour shared by the stages: clear errors instead of tracebacks."""

from __future__ import annotations

import subprocess
import sys

import pytest
import trimesh

from .conftest import ROOT

_NO_RAY = """
import sys
sys.modules["ray"] = None  # as if the ray extra were not installed
from bptdata.cli import main
main(sys.argv[1:])
"""


def test_engine_ray_without_ray_is_a_clear_error(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    trimesh.creation.box().export(src / "box.obj")
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            _NO_RAY,
            "ingest",
            str(src),
            "--out",
            str(tmp_path / "out"),
            "--engine",
            "ray",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "--engine ray needs Ray" in proc.stderr and "bptdata[ray]" in proc.stderr


@pytest.mark.parametrize(
    "before",
    [
        "",
        "import numpy, threading, time\n"
        "threading.Thread(target=time.sleep, args=(30,), daemon=True).start()\n",
    ],
    ids=["one thread", "other threads"],
)
def test_ctrl_c_while_trimesh_imports_is_not_lost(tmp_path, before):
    """trimesh's imports catch BaseException: a SIGINT while they run was swallowed. The CLI's
    runner holds it until they are done, then it arrives (a KeyboardInterrupt), also when the
    process has other threads (numpy's BLAS pool, a thread of the caller's) the signal may reach."""
    script = tmp_path / "kick.py"
    script.write_text(
        before + "import importlib.abc, os, signal, sys\n"
        "class Kick(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path, target=None):\n"
        "        if name == 'trimesh.path':  # inside trimesh's try/except BaseException\n"
        "            sys.meta_path.remove(self)\n"
        "            os.kill(os.getpid(), signal.SIGINT)\n"
        "        return None\n"
        "sys.meta_path.insert(0, Kick())\n"
        "from bptdata.cli import run\n"
        "sys.argv = ['bptdata', '--version']\n"
        "try:\n"
        "    run()\n"
        "except KeyboardInterrupt:\n"
        "    import trimesh\n"
        "    print('interrupted', type(trimesh.path).__name__)\n"
        "    sys.exit(3)\n"
        "print('not interrupted')\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert (out.returncode, out.stdout.strip()) == (3, "interrupted module"), out.stderr


def test_importing_bptdata_changes_nothing_in_the_process(tmp_path):
    """A library import leaves the caller's process alone: Python's own SIGINT handler and
    trimesh's own unique_id, after ``import bptdata`` and after using what it exports."""
    box = tmp_path / "box.glb"
    trimesh.creation.box().export(box)
    code = (
        "import signal, sys, bptdata\n"
        "assert signal.getsignal(signal.SIGINT) is signal.default_int_handler\n"
        "assert 'trimesh' not in sys.modules\n"
        "from bptdata import encode, load_mesh, preprocess\n"
        "import trimesh\n"
        "assert signal.getsignal(signal.SIGINT) is signal.default_int_handler\n"
        "assert trimesh.util.unique_id.__module__ == 'trimesh.util'\n"
        "raw = load_mesh(sys.argv[1])\n"
        "q = preprocess(raw.vertices, raw.faces)\n"
        "assert trimesh.util.unique_id.__module__ == 'trimesh.util'\n"
        "assert signal.getsignal(signal.SIGINT) is signal.default_int_handler\n"
        "print(len(encode(q.vertices, q.faces)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(box)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) > 0


def test_sigterm_and_ctrl_c_stop_a_stage_with_a_way_on(capsys):
    """SIGTERM (``kill``, ``timeout``, a scheduler) stops a resumable stage as Ctrl-C does (it
    killed the process with its children left running); both say how to go on and exit 143 or
    130, and the previous SIGTERM handler comes back."""
    import os
    import signal
    import time

    from bptdata.cli.runner import resumable

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as stop:
        with resumable("ingest"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
            raise AssertionError("SIGTERM did not stop the stage")
    assert stop.value.code == 143
    assert "ingest terminated: run the same command again to resume" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is before
    with pytest.raises(SystemExit) as stop:
        with resumable("tokenize"):
            raise KeyboardInterrupt
    assert stop.value.code == 130
    assert "tokenize interrupted" in capsys.readouterr().err


def test_ingest_cli_small_things(tmp_path):
    """``--address`` without the ray engine is an error (it was ignored), one shard is "1
    shard", an input with no files says so."""
    from click.testing import CliRunner

    from bptdata.cli import main

    src = tmp_path / "in"
    src.mkdir()
    trimesh.creation.box().export(src / "box.obj")
    runner = CliRunner()
    res = runner.invoke(
        main, ["ingest", str(src), "--out", str(tmp_path / "a"), "--address", "auto"]
    )
    assert res.exit_code == 1 and "for the ray engine" in res.output, res.output
    res = runner.invoke(main, ["ingest", str(src), "--out", str(tmp_path / "b")])
    assert res.exit_code == 0 and "(1 shard)" in res.output, res.output
    (tmp_path / "none").mkdir()
    res = runner.invoke(main, ["ingest", str(tmp_path / "none"), "--out", str(tmp_path / "c")])
    assert res.exit_code == 0 and "warning: no files under" in res.output, res.output


def test_every_option_says_what_it_does():
    """`--help` of every command describes each of its options (not just a name and type)."""
    import click

    from bptdata.cli import main

    def walk(cmd, path):
        yield path, cmd
        for name, sub in getattr(cmd, "commands", {}).items():
            yield from walk(sub, f"{path} {name}")

    bare = [
        f"{path} {opt.opts[0]}"
        for path, cmd in walk(main, "bptdata")
        for opt in cmd.params
        if isinstance(opt, click.Option) and not (opt.help or "").strip()
    ]
    assert not bare, f"options without a description: {bare}"
