"""Pipeline presets: found by name or path, fully resolved, strict about unknown keys."""

from __future__ import annotations

import dataclasses
import json

import pytest
from click.testing import CliRunner

from bptdata.cli import main
from bptdata.ingest.config import Pipeline, PipelineError, load_pipeline, preset_names


def test_presets():
    assert {"default", "reference"} <= set(preset_names())
    d = load_pipeline("default")
    assert d == Pipeline()  # the file and the dataclass defaults agree
    assert d.quantize.bits == 7 and d.quantize.drop_duplicate_faces and d.dedup.enabled
    assert len(d.filters.rules) == 8
    r = load_pipeline("reference")
    assert r.filters.rules == () and not r.dedup.enabled
    assert not r.quantize.drop_duplicate_faces and r.quantize.bits == 7
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.name = "x"
    json.dumps(r.to_dict())


def test_every_key_of_the_presets_is_commented():
    from bptdata.ingest.config import find_pipeline

    for name in ["default", "reference"]:
        lines = find_pipeline(name).read_text().splitlines()
        comments = " ".join(ln for ln in lines if ln.startswith("#"))
        for i, line in enumerate(lines):
            if "=" in line and not line.startswith(("#", " ")):
                key = line.split("=")[0].strip()
                assert lines[i - 1].startswith("#") or key in comments, (name, key)


def test_path_and_partial_file(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text("[filters]\nmin_faces = 10\n[load]\ntimeout_s = 5\n")
    cfg = load_pipeline(p)
    assert cfg.name == "mine" and cfg.filters.min_faces == 10 and cfg.load.timeout_s == 5.0
    assert cfg.filters.max_components == Pipeline().filters.max_components


@pytest.mark.parametrize(
    "text, match",
    [
        ("[filters]\nmin_face = 3\n", "unknown key \\[filters\\] min_face"),
        ("[filter]\n", "unknown section"),
        ("[filters]\nrules = ['nope']\n", "unknown filter rule"),
        ("[load]\ntimeout_s = 'x'\n", "must be a number"),
        ("[load]\nunsafe_reference = 'maybe'\n", "reject"),
        ("[dedup\n", "cannot read"),
        # values out of range were taken: 20 bits wrapped in the int16 vertices, a timeout of
        # 0 failed the run, nan turned the timeout off
        ("[quantize]\nbits = 20\n", "bits must be >= 1 and <= 15, not 20"),
        ("[load]\ntimeout_s = 0\n", "timeout_s must be > 0"),
        ("[load]\ntimeout_s = nan\n", "timeout_s must be a finite number"),
        ("[load]\nmax_faces = -1\n", "max_faces must be >= 1"),
        ("[load]\nmax_memory_mb = -5\n", "max_memory_mb must be >= 0"),
        ("[load]\nmax_faces = 2.5\n", "max_faces must be a whole number"),
        ("[metrics]\ndecimate_fraction = 2.0\n", "decimate_fraction must be > 0 and <= 1"),
        ("[filters]\nmax_lattice_share = 1.5\n", "max_lattice_share must be >= 0 and <= 1"),
        ("[filters]\nmin_decimation_residual = -0.1\n", "must be >= 0"),
        ("[discover]\nextensions = [1]\n", "must be a list of strings"),
        ("[discover]\nextensions = ['.obj']\n", "without the dot .* write 'obj'"),
        (b"\xff\xfe[load]\n", "cannot read"),
    ],
)
def test_bad_files_name_the_problem(tmp_path, text, match):
    p = tmp_path / "bad.toml"
    p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
    with pytest.raises(PipelineError, match=match) as exc:
        load_pipeline(p)
    assert str(p) in str(exc.value)


def test_unknown_preset():
    with pytest.raises(PipelineError, match="presets: .*default"):
        load_pipeline("nonexistent")


def test_cli_ingest(tmp_path):
    import trimesh

    src = tmp_path / "in"
    src.mkdir()
    trimesh.creation.box().export(src / "box.obj")
    trimesh.creation.box().export(src / "copy.obj")
    (src / "readme.txt").write_text("hi")
    res = CliRunner().invoke(main, ["ingest", str(src), "--out", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert "kept" in res.output and "duplicate" in res.output and "unsupported_format" in res.output
    bad = CliRunner().invoke(
        main, ["ingest", str(src), "--out", str(tmp_path / "o2"), "--pipeline", "nope"]
    )
    assert bad.exit_code != 0 and "unknown pipeline" in bad.output
    assert "Example" in CliRunner().invoke(main, ["ingest", "--help"]).output


def test_single_files_as_sources(tmp_path):
    import trimesh

    from bptdata.dataset import iter_records
    from bptdata.ingest.stage import ingest

    trimesh.creation.box().export(tmp_path / "a.obj")
    trimesh.creation.icosphere(subdivisions=1).export(tmp_path / "b.ply")
    m = ingest([tmp_path / "a.obj", tmp_path / "b.ply"], tmp_path / "out", "reference")
    assert m["counts"]["kept"] == 2
    assert [r["source"] for r in iter_records(tmp_path / "out", ["source"])] == ["a.obj", "b.ply"]
