"""``ingest --overrides``: a curator's decisions by file sha256, byte-identical on a re-run."""

from __future__ import annotations

import shutil

import pytest
from click.testing import CliRunner

from bptdata.cli import main
from bptdata.dataset import DatasetError, iter_records, read_rejects, sha256_file
from bptdata.ingest import ingest
from bptdata.ingest.config import PipelineError, load_pipeline
from bptdata.ingest.overrides import with_overrides
from bptdata.review import DecisionLog


def outcome(out):
    """kept source -> (review, review_overrode); rejected source -> (stage, reason)."""
    cols = ["source", "review", "review_overrode"]
    kept = {r["source"]: (r["review"], r["review_overrode"]) for r in iter_records(out, cols)}
    rej = {r["source"]: (r["stage"], r["reason"]) for r in read_rejects(out).to_pylist()}
    return kept, rej


def files_of(out):
    return {p.name: sha256_file(p) for p in sorted(out.iterdir()) if p.is_file()}


@pytest.fixture
def decided(reviewed, tmp_path):
    """A copy of the corpus with the file a curator rejected moved and renamed, and the
    decisions: keep a scan the filters rejected, reject an artist file they kept."""
    corpus, meshes = reviewed
    kept, rej = outcome(meshes)
    scan = sorted(s for s, (_, reason) in rej.items() if reason == "dense_uniform")[0]
    shas = [sha256_file(p) for p in corpus.rglob("*") if p.is_file()]
    artist = sorted(s for s in kept if shas.count(sha256_file(corpus / s)) == 1)[0]  # no copies
    log = DecisionLog(tmp_path / "review.jsonl")
    log.append(sha256_file(corpus / scan), scan, "keep")
    log.append(sha256_file(corpus / artist), artist, "reject", "looks broken")
    copy = tmp_path / "corpus"
    shutil.copytree(corpus, copy)
    moved = "moved/" + artist.replace("/", "-").replace(".", "-renamed.", 1)
    (copy / "moved").mkdir()
    (copy / artist).rename(copy / moved)
    return copy, log.path, scan, artist, moved, kept


def test_overrides_keep_reject_and_follow_a_moved_file(decided, tmp_path):
    copy, decisions, scan, artist, moved, before = decided
    cfg = with_overrides(load_pipeline("default"), decisions)
    out = tmp_path / "out"
    manifest = ingest([copy], out, cfg)
    kept, rej = outcome(out)
    assert kept[scan] == ("keep", "dense_uniform")  # kept despite the filter, and marked
    assert rej[moved] == ("review", "reviewed_reject")  # renamed and moved: same bytes
    assert artist not in kept and moved not in kept
    assert set(kept) == (set(before) - {artist}) | {scan}
    assert all(v == ("", "") for s, v in kept.items() if s != scan)
    assert manifest["counts"]["reasons"]["reviewed_reject"] == 1
    detail = {r["source"]: r["detail"] for r in read_rejects(out).to_pylist()}[moved]
    assert detail == "rejected by a curator: looks broken"
    assert [d[1] for d in manifest["config"]["review"]["decisions"]] == sorted(["keep", "reject"])

    # the same command again, into a new folder and into the same one: the same bytes
    again = tmp_path / "again"
    ingest([copy], again, with_overrides(load_pipeline("default"), decisions))
    assert files_of(again) == files_of(out)
    first = files_of(out)
    ingest([copy], out, with_overrides(load_pipeline("default"), decisions))
    assert files_of(out) == first

    # more decisions are another configuration: the resume is refused and says so
    DecisionLog(decisions).append(sha256_file(copy / moved), moved, "clear")
    with pytest.raises(DatasetError, match="configuration"):
        ingest([copy], out, with_overrides(load_pipeline("default"), decisions))


def test_cli_flag_and_preset_key_agree(decided, tmp_path):
    copy, decisions, scan, _, moved, _ = decided
    res = CliRunner().invoke(
        main, ["ingest", str(copy), "--out", str(tmp_path / "cli"), "--overrides", str(decisions)]
    )
    assert res.exit_code == 0, res.output
    assert "reviewed_reject" in res.output
    toml = tmp_path / "reviewed.toml"
    toml.write_text('name = "default"\n[review]\noverrides = "review.jsonl"\n')  # beside it
    ingest([copy], tmp_path / "preset", load_pipeline(toml))
    assert outcome(tmp_path / "preset") == outcome(tmp_path / "cli")
    assert outcome(tmp_path / "cli")[0][scan] == ("keep", "dense_uniform")


def test_bad_overrides_are_one_line_errors(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('[review]\noverrides = "missing.jsonl"\n')
    with pytest.raises(PipelineError, match=r"p\.toml: \[review\] overrides: .*missing\.jsonl"):
        load_pipeline(toml)
    toml.write_text("[review]\ndecisions = []\n")
    with pytest.raises(PipelineError, match="unknown key"):
        load_pipeline(toml)
    bad = tmp_path / "review.jsonl"
    bad.write_text('{"file_sha256": "x", "decision": "keep"}\n')
    with pytest.raises(PipelineError, match="line 1"):
        with_overrides(load_pipeline("default"), bad)
