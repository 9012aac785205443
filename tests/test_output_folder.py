"""Where a run may write: ``--out`` is a new, empty or bptdata folder, outside the inputs, and one
run at a time writes it; a refusal says why (and touches nothing)."""

from __future__ import annotations

import json

import pytest
import trimesh

from bptdata.dataset import DatasetError
from bptdata.dataset.folder import claim_output
from bptdata.ingest.stage import ingest


@pytest.fixture
def src(tmp_path):
    src = tmp_path / "assets"
    src.mkdir()
    trimesh.creation.box().export(src / "box.obj")
    trimesh.creation.icosphere(1).export(src / "ball.obj")
    (src / "notes.tmp").write_text("a user's file, not bptdata's")
    return src


def _files(folder) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_out_never_an_input_folder_or_one_holding_it(src, tmp_path):
    before = _files(tmp_path)
    for out in (src, tmp_path):
        with pytest.raises(DatasetError, match="is an input folder or holds one"):
            ingest([src], out)
    with pytest.raises(DatasetError, match="is an input folder or holds one"):
        ingest([src / "box.obj"], src)  # a single file's folder holds it
    assert _files(tmp_path) == before  # notes.tmp was deleted before: a run's leftovers


def test_out_a_folder_of_other_files_is_refused_untouched(src, tmp_path):
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "draft.tmp").write_text("important")
    (docs / "sub").mkdir()
    with pytest.raises(DatasetError, match="is not empty and holds no bptdata run"):
        ingest([src], docs)
    assert _files(docs) == {"draft.tmp": b"important"}
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(DatasetError, match="exists and is not a folder"):
        ingest([src], afile)
    with pytest.raises(DatasetError, match="cannot be made a folder"):
        ingest([src], afile / "sub")


def test_a_run_killed_before_its_fingerprint_resumes(src, tmp_path):
    """A folder holding only the ``_units`` a run made before it wrote run.json is its own."""
    out = tmp_path / "out"
    (out / "_units").mkdir(parents=True)
    (out / "_units" / "run.json.tmp").write_text("{")
    manifest = ingest([src], out)
    assert manifest["counts"]["kept"] == 2
    assert ingest([src], out)["counts"] == manifest["counts"]  # and a finished one resumes


def test_a_second_run_on_a_folder_in_use_is_refused(src, tmp_path):
    out = tmp_path / "out"
    with claim_output(out):  # as a run in another process holds it
        with pytest.raises(DatasetError, match="another bptdata run is writing it"):
            ingest([src], out)
    assert ingest([src], out)["counts"]["kept"] == 2  # free once it ends


def test_a_refused_resume_says_what_differs(src, tmp_path):
    out = tmp_path / "out"
    ingest([src], out)
    trimesh.creation.cylinder(1, 2).export(src / "can.obj")
    with pytest.raises(DatasetError, match=r"differs in the input files \(one added"):
        ingest([src], out)
    (src / "can.obj").unlink()
    with pytest.raises(DatasetError, match=r"differs in the configuration \(pipeline\)$|pipeline"):
        ingest([src], out, "reference")
    (out / "_units" / "run.json").write_text('{"kind": "mes')
    with pytest.raises(DatasetError, match="run.json: unreadable"):
        ingest([src], out)
    json.loads((out / "manifest.json").read_text())  # the finished run is left as it was


def test_an_input_path_that_is_not_utf8_is_refused(tmp_path):
    """The manifest (JSON) records the input paths: a lone surrogate there broke strict
    readers."""
    import os

    bad = os.fsdecode(bytes(tmp_path) + b"/bad\xffsrc")
    os.mkdir(bad)
    trimesh.creation.box().export(os.path.join(bad, "box.obj"))
    with pytest.raises(DatasetError, match="not valid UTF-8"):
        ingest([bad], tmp_path / "out")


def test_a_stage_cut_short_while_removed_resumes(src, tmp_path):
    """A run killed while it removed its finished stage leaves it without run.json: the same
    command finishes (it was refused as a foreign folder for good)."""
    out = tmp_path / "out"
    ingest([src], out)
    before = _files(out)
    stage = out / "_stage"
    (stage / "_units").mkdir(parents=True)
    (stage / "_units" / "00000.json").write_text("{}")
    (stage / "data").mkdir()
    (stage / "data" / "shard-00000.parquet").write_bytes(b"half")
    ingest([src], out)
    assert _files(out) == before and not stage.exists()


def test_a_fingerprint_that_is_not_an_object_is_unreadable(src, tmp_path):
    out = tmp_path / "out"
    ingest([src], out)
    (out / "_units" / "run.json").write_text("[]")
    with pytest.raises(DatasetError, match="run.json: unreadable"):
        ingest([src], out)


def test_tokenize_never_writes_into_its_meshes_dataset(src, tmp_path):
    from bptdata.tokenize import TokenizeError, tokenize_dataset

    meshes = tmp_path / "meshes"
    ingest([src], meshes)
    for out in (meshes, tmp_path):
        with pytest.raises(TokenizeError, match="is the meshes dataset or holds it"):
            tokenize_dataset(meshes, out)
