"""``export`` and the sampler's writes on a read-only and on a full filesystem: one line naming
the file, and no temporary file left behind. Real failing writes: a small tmpfs (mounted when
the tests may mount) and RLIMIT_FSIZE (any user)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from bptdata.cli import main  # noqa: E402

from .toy_release import toy_release_run  # noqa: E402


@contextlib.contextmanager
def _tmpfs(where: Path, options: str):
    """A tmpfs mounted at ``where`` with ``options`` (skip the test where mounting fails)."""
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return toy_release_run(tmp_path_factory.mktemp("toy") / "run")


def _export(toy: Path, out: Path):
    return CliRunner().invoke(main, ["export", str(toy), "--format", "release", "--out", str(out)])


@pytest.mark.parametrize(
    "options, problem", [("ro,size=1m", "read-only file system"), ("size=256k", "no space left")]
)
def test_export_on_a_read_only_or_full_filesystem(toy, tmp_path, options, problem):
    with _tmpfs(tmp_path / "mnt", options) as mnt:
        r = _export(toy, mnt / "model.pt")
        assert r.exit_code == 1, r.output
        line = r.output.strip()
        assert "\n" not in line and problem in line and f"{mnt / 'model.pt'}:" in line, line
        assert "internal error" not in line and "inline_container" not in line
        assert list(mnt.iterdir()) == []  # neither the file nor model.pt.tmp


_LIMITED = textwrap.dedent(
    """
    import resource, sys
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
    sys.argv = ["bptdata"] + sys.argv[1:]
    from bptdata.cli import main
    main()
    """
)


def test_export_past_the_file_size_limit(toy, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            _LIMITED,
            "export",
            str(toy),
            "--format",
            "release",
            "--out",
            str(out / "model.pt"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1, r.stderr
    err = r.stderr.strip()
    assert "\n" not in err and f"{out / 'model.pt'}:" in err and "too large" in err.lower(), err
    assert list(out.iterdir()) == []


def test_export_into_a_missing_parent_under_a_file_is_named(toy, tmp_path):
    (tmp_path / "afile").write_text("x")
    r = _export(toy, tmp_path / "afile" / "model.pt")
    assert r.exit_code == 1 and "afile" in r.output and "internal error" not in r.output
    assert "\n" not in r.output.strip()
    assert os.listdir(tmp_path) == ["afile"]
