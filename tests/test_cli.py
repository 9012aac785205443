"""CLI behaviour shared by the stages: clear errors instead of tracebacks."""

from __future__ import annotations

import subprocess
import sys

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
        [sys.executable, "-c", _NO_RAY, "ingest", str(src), "--out", str(tmp_path / "out"),
         "--engine", "ray"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "--engine ray needs Ray" in proc.stderr and "bptdata[ray]" in proc.stderr
