"""A third stage needs only its units and its unit function: run_stage does the lifecycle."""

from __future__ import annotations

import json

import pyarrow as pa

from bptdata.dataset import iter_records, load_manifest, read_rejects
from bptdata.dataset.units import Unit, UnitResult, write_unit
from bptdata.record import Reject
from bptdata.run.stage import Stage, run_stage
from bptdata.tokenize import tokenize_dataset

from ..mesh_fixtures import synthetic_dataset

SCHEMA = pa.schema([pa.field("uid", pa.string()), pa.field("square", pa.int64())])


def square_unit(unit: Unit, out: str):
    """Squares of the unit's numbers; odd ones rejected."""
    kept = [n for n in unit.items if n % 2 == 0]
    rejects = [Reject(f"n{n}", "square", "odd", f"{n} is odd") for n in unit.items if n % 2]
    table = pa.table({"uid": [f"n{n}" for n in kept], "square": [n * n for n in kept]}, SCHEMA)
    return write_unit(out, unit.index, UnitResult(table, rejects, discovered=len(unit.items)))


class Squares(Stage):
    name, kind, schema, item = "square", "numbers", SCHEMA, "number"
    unit_fn = staticmethod(square_unit)

    def __init__(self, n: int):
        self.n, self.config, self.inputs = n, {"n": n}, {"count": n}

    def units(self):
        return [Unit(i, list(range(i * 4, min(i * 4 + 4, self.n)))) for i in range(-(-self.n // 4))]


def test_a_stage_that_supplies_units_and_a_unit_function(tmp_path):
    m = run_stage(Squares(10), tmp_path / "sq", workers=2)
    assert m["counts"] == {"discovered": 10, "kept": 5, "rejected": 5, "reasons": {"odd": 5}}
    assert [r["square"] for r in iter_records(tmp_path / "sq")] == [0, 4, 16, 36, 64]
    assert read_rejects(tmp_path / "sq").num_rows == 5
    assert (tmp_path / "sq" / "README.md").read_text().startswith("---\nconfigs:")
    before = (tmp_path / "sq" / "manifest.json").read_bytes()
    again = run_stage(Squares(10), tmp_path / "sq")  # a resume: every unit is done
    assert again["timings"]["cpu_s"] == m["timings"]["cpu_s"]
    assert (tmp_path / "sq" / "manifest.json").read_bytes() == before


def test_every_stage_writes_the_same_manifest_keys(tmp_path):
    run_stage(Squares(3), tmp_path / "sq")
    meshes = synthetic_dataset(tmp_path / "m", 5)
    tokenize_dataset(meshes, tmp_path / "t", max_len=0, num_points=16)
    keys = {json.dumps(sorted(load_manifest(d))) for d in (tmp_path / "sq", tmp_path / "t")}
    assert len(keys) == 1
    assert sorted(load_manifest(tmp_path / "t")) == [
        "bptdata_version",
        "columns",
        "config",
        "counts",
        "format",
        "inputs",
        "kind",
        "licences",
        "rejects",
        "shards",
        "stage",
    ]


def licence_unit(unit: Unit, out: str):
    """Keeps nothing; rejects each item as a file that is not a mesh."""
    rejects = [Reject(s, "discover", "unsupported_format", "not a mesh") for s in unit.items]
    return write_unit(out, unit.index, UnitResult(None, rejects, discovered=len(unit.items)))


class Files(Squares):
    unit_fn = staticmethod(licence_unit)

    def units(self):
        return [Unit(0, ["kit/LICENSE.txt", "kit/notes.txt", "COPYING"])]


def test_the_card_names_the_licence_files_among_the_inputs(tmp_path):
    m = run_stage(Files(3), tmp_path / "f")
    assert m["licences"] == ["COPYING", "kit/LICENSE.txt"]
    card = (tmp_path / "f" / "README.md").read_text()
    assert "\nlicense: other\n" in card and "- `kit/LICENSE.txt`" in card
    assert "notes.txt" not in card
