"""``[filters] quality_model``: a pipeline names a refitted model file (scripts/fit_quality.py
--out), and ingest scores with it."""

from __future__ import annotations

import json

import pytest

from bptdata.dataset import iter_records, read_rejects
from bptdata.ingest import ingest
from bptdata.ingest.config import PipelineError, load_pipeline
from bptdata.quality_model import MODEL_PATH


def test_a_named_model_scores_the_run(reviewed, tmp_path):
    corpus, meshes = reviewed
    big = {
        r["source"] for r in iter_records(meshes, ["source", "num_faces"]) if r["num_faces"] >= 250
    }
    assert big  # artist assets the shipped model keeps
    model = json.loads(MODEL_PATH.read_text())
    model["calibration"] = [1.0, -200.0]  # every mesh now scores 0
    (tmp_path / "harsh.json").write_text(json.dumps(model))
    toml = tmp_path / "harsh.toml"
    toml.write_text('[filters]\nquality_model = "harsh.json"\n')
    cfg = load_pipeline(toml)
    assert cfg.filters.quality_model == str(tmp_path / "harsh.json")
    assert len(cfg.filters.quality_model_sha256) == 64
    out = tmp_path / "out"
    manifest = ingest([corpus], out, cfg)
    rej = {r["source"]: r["reason"] for r in read_rejects(out).to_pylist()}
    assert all(rej.get(s) == "decimated_scan" for s in big), rej
    assert manifest["config"]["filters"]["quality_model_sha256"] == cfg.filters.quality_model_sha256


def test_a_bad_model_is_a_one_line_error(tmp_path):
    toml = tmp_path / "p.toml"
    (tmp_path / "m.json").write_text('{"features": ["x"]}')
    toml.write_text('[filters]\nquality_model = "m.json"\n')
    with pytest.raises(PipelineError, match=r"quality_model: .*m\.json: fitted on other features"):
        load_pipeline(toml)
    toml.write_text('[filters]\nquality_model = "none.json"\n')
    with pytest.raises(PipelineError, match="none.json: cannot read"):
        load_pipeline(toml)
