"""A read-only --out and a full disk end ingest, tokenize, stats, train and sample in one line
naming the path; a data stage cut short by a full disk resumes to the bytes of an uninterrupted
run once there is room.

The disks are real: a tmpfs mounted read-only, or with a size limit (``mount -t tmpfs``, which
needs root; without it the full-disk tests skip and the read-only ones use a folder of mode 555).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from bptdata.cli import main

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import (  # noqa: E402
    make_train_dataset,
    small_meshes,
    tiny_config,
    write_meshes,
    write_toml,
)


def _mount(where: Path, options: str) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        return False
    cmd = ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)]
    return subprocess.run(cmd, capture_output=True).returncode == 0


@contextlib.contextmanager
def tmpfs(where: Path, options: str):
    """A tmpfs mounted at ``where`` for the block (skip the test where none can be)."""
    if not _mount(where, options):
        pytest.skip("mounting a tmpfs needs root")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@contextlib.contextmanager
def read_only(where: Path):
    """A read-only folder: a tmpfs mounted ro (root ignores mode bits), else mode 555."""
    if _mount(where, "ro,size=64k"):
        try:
            yield where
        finally:
            subprocess.run(["umount", "-l", str(where)], capture_output=True)
    else:
        where.chmod(0o555)
        try:
            yield where
        finally:
            where.chmod(0o755)


@contextlib.contextmanager
def full_disk(where: Path):
    """A tmpfs with no byte left: a filler file takes all of it."""
    with tmpfs(where, "size=256k"):
        with open(where / "filler", "wb") as fh, contextlib.suppress(OSError):
            fh.write(b"\0" * (256 << 10))
        yield where


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Assets, their meshes dataset, a training dataset and a one-step run."""
    pytest.importorskip("torch")
    from bptdata.train.loop import train

    base = tmp_path_factory.mktemp("oserr")
    assets = base / "assets"
    write_meshes(assets, small_meshes())
    assert _cli("ingest", assets, "--out", base / "meshes").exit_code == 0
    data = make_train_dataset(base / "train", small_meshes(), num_points=64)
    write_toml(base / "cfg.toml", tiny_config(max_steps=1))
    train(data, base / "run", tiny_config(max_steps=1), log=lambda s: None)
    return base


def _cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


COMMANDS = {
    "ingest": lambda b, out: ("ingest", b / "assets", "--out", out / "x"),
    "tokenize": lambda b, out: ("tokenize", b / "meshes", "--out", out / "x", "--points", 64),
    "stats": lambda b, out: ("stats", b / "train", "--no-compare", "--report", out / "x"),
    "train": lambda b, out: ("train", b / "train", "--out", out / "x", "--config", b / "cfg.toml"),
    "sample": lambda b, out: (
        "sample",
        b / "run",
        "--input",
        b / "assets" / "cube.obj",
        "--out",
        out / "x",
        "--max-tokens",
        30,
    ),
}


def _one_line(res) -> str:
    assert res.exit_code == 1, res.output
    lines = res.stderr.strip().splitlines()
    assert lines and "Traceback" not in res.stderr and lines[-1].startswith("Error: "), res.stderr
    return lines[-1]


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_read_only_out_is_one_line(made, tmp_path, command):
    with read_only(tmp_path / "ro") as ro:
        line = _one_line(_cli(*COMMANDS[command](made, ro)))
    assert f"{ro / 'x'}: " in line
    assert "read-only file system" in line or "permission denied" in line


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_full_disk_is_one_line(made, tmp_path, command):
    with full_disk(tmp_path / "full") as full:
        line = _one_line(_cli(*COMMANDS[command](made, full)))
        assert not list(full.rglob("*.tmp")), "a half-written file was left"
    assert f"{full / 'x'}" in line and "no space left on device; free some space" in line
    if command == "train":
        assert "--resume" in line


def _files(out: Path) -> dict[str, bytes]:
    """Shards, rejects and manifest, less the manifest's path of the meshes dataset read."""
    names = sorted(out.glob("data/shard-*.parquet")) + [out / "rejects" / "rejects.parquet"]
    files = {p.name: p.read_bytes() for p in names}
    manifest = json.loads((out / "manifest.json").read_text())
    if isinstance(manifest["inputs"], dict):  # tokenize's; ingest's is the input roots
        manifest["inputs"].pop("meshes_dir")
    return {**files, "manifest.json": manifest}


def test_a_full_disk_mid_run_resumes_to_the_same_bytes(tmp_path):
    pipe = tmp_path / "p.toml"
    pipe.write_text('name = "units-of-one"\n[discover]\nfiles_per_unit = 1\n')
    write_meshes(tmp_path / "assets", small_meshes())
    ref = tmp_path / "ref"
    assert (
        _cli("ingest", tmp_path / "assets", "--out", ref / "m", "--pipeline", pipe).exit_code == 0
    )
    tok = ("--points", 20000, "--max-len", 0, "--shard-rows", 1)  # points fill the disk
    assert _cli("tokenize", ref / "m", "--out", ref / "t", *tok).exit_code == 0
    size = sum(p.stat().st_size for p in (ref / "t").glob("data/shard-*.parquet"))
    with tmpfs(tmp_path / "disk", f"size={size // 2 // 4096 * 4096}") as disk:
        ingest = ("ingest", tmp_path / "assets", "--out", disk / "m", "--pipeline", pipe)
        assert _cli(*ingest).exit_code == 0  # meshes are tiny beside points: they fit
        line = _one_line(_cli("tokenize", disk / "m", "--out", disk / "t", *tok))
        assert "no space left on device" in line and "it resumes" in line
        done = sorted(p.name for p in (disk / "t").glob("data/shard-*.parquet"))
        assert 0 < len(done) < 8 and not list(disk.rglob("*.tmp"))
        remount = ["mount", "-o", "remount,size=64m", str(disk)]
        subprocess.run(remount, check=True)  # space freed
        assert _cli("tokenize", disk / "m", "--out", disk / "t", *tok).exit_code == 0
        assert _files(disk / "t") == _files(ref / "t")
        assert _files(disk / "m") == _files(ref / "m")
