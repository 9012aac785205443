"""A dataset folder read by its path with pyarrow, pandas, polars, DuckDB, Hugging Face and ours."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from bptdata.dataset import iter_records, load_manifest, read_rejects, shard_paths
from bptdata.schema import REJECT_SCHEMA
from bptdata.tokenize import tokenize_dataset

from .mesh_fixtures import synthetic_dataset

COLUMNS = ["uid", "source", "tokens", "num_tokens", "num_faces", "num_vertices", "ratio"]
ARRAYS = {"vertices": np.int16, "faces": np.int32, "points": np.float32, "normals": np.float32}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    base = tmp_path_factory.mktemp("readers")
    meshes = synthetic_dataset(base / "meshes", 12, shard_rows=5)
    # max_len rejects some rows: the rejects table is not empty, and must stay out of the rows
    tokenize_dataset(
        meshes, base / "train", max_len=60, num_points=300, shard_rows=4, row_group_rows=2
    )
    assert read_rejects(base / "train").num_rows > 0
    return base


@pytest.fixture(scope="module")
def train(base):
    return base / "train"


def _canon(rows) -> list[dict]:
    """Rows as plain values: scalars as Python numbers, nested lists as numpy arrays."""
    out = []
    for r in rows:
        c = {}
        for k in COLUMNS:
            v = r[k]
            if k == "tokens":
                v = np.asarray(list(v), dtype=np.int64)
            elif k == "ratio":
                v = float(np.float32(v))
            elif k not in ("uid", "source"):
                v = int(v)
            c[k] = v
        for k, dt in ARRAYS.items():
            c[k] = np.asarray([list(p) for p in r[k]], dtype=dt).reshape(-1, 3)
        out.append(c)
    return out


def _assert_same(a: list[dict], b: list[dict]):
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], np.ndarray):
                assert x[k].dtype == y[k].dtype, k
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
            else:
                assert x[k] == y[k], k


@pytest.fixture(scope="module")
def reference(train):
    rows = []
    for p in shard_paths(train):
        rows += pq.read_table(p).to_pylist()
    return _canon(rows)


# Every reader is given the rows' folder, DIR/data, and nothing else: what a user types.


def test_pandas(train, reference):
    import pandas as pd

    df = pd.read_parquet(train / "data")
    _assert_same(_canon(df.to_dict("records")), reference)


def test_pyarrow_dataset(train, reference):
    import pyarrow.dataset as ds

    _assert_same(_canon(ds.dataset(train / "data").to_table().to_pylist()), reference)


def test_polars(train, reference):
    import polars as pl

    _assert_same(_canon(pl.read_parquet(train / "data").to_dicts()), reference)


def test_duckdb(train, reference):
    import duckdb

    con = duckdb.connect()
    rel = con.sql(
        "SELECT * EXCLUDE (filename, file_row_number) FROM read_parquet("
        f"'{train / 'data'}', filename = true, file_row_number = true) "
        "ORDER BY filename, file_row_number"
    )
    names = rel.columns
    _assert_same(_canon(dict(zip(names, row)) for row in rel.fetchall()), reference)


def test_hugging_face_datasets(train, reference, tmp_path):
    datasets = pytest.importorskip("datasets")
    ds = datasets.load_dataset(
        "parquet", data_dir=str(train / "data"), split="train", cache_dir=str(tmp_path)
    )
    assert ds.num_rows == len(reference)
    _assert_same(_canon(ds), reference)


def test_hugging_face_reads_the_folder_by_its_card(train, reference, tmp_path):
    """``load_dataset(DIR)``: the card's configs give the rows alone, with the card's features."""
    datasets = pytest.importorskip("datasets")
    ds = datasets.load_dataset(str(train), split="train", cache_dir=str(tmp_path))
    _assert_same(_canon(ds), reference)
    rejects = datasets.load_dataset(str(train), "rejects", split="train", cache_dir=str(tmp_path))
    assert rejects.num_rows == read_rejects(train).num_rows
    assert set(rejects.column_names) == set(REJECT_SCHEMA.names)


@pytest.mark.parametrize("kind", ["meshes", "train"])
def test_the_card_carries_the_hub_metadata(base, kind):
    """The card's features are what ``datasets`` itself derives from the shards' schema."""
    datasets = pytest.importorskip("datasets")
    yaml = pytest.importorskip("yaml")
    text = (base / kind / "README.md").read_text()
    meta = yaml.safe_load(text.split("---\n")[1])
    assert [c["config_name"] for c in meta["configs"]] == ["default", "rejects"]
    assert meta["configs"][0]["data_files"] == [{"split": "train", "path": "data/*.parquet"}]
    schema = pq.read_schema(shard_paths(base / kind)[0])
    info = {i["config_name"]: i["features"] for i in meta["dataset_info"]}
    assert info["default"] == datasets.Features.from_arrow_schema(schema)._to_yaml_list()
    want = datasets.Features.from_arrow_schema(REJECT_SCHEMA)._to_yaml_list()
    assert info["rejects"] == want
    assert meta["license"] == "unknown"  # no licence file among the inputs


def test_every_reader_reads_a_meshes_dataset_by_its_folder(base, tmp_path):
    import duckdb
    import pandas as pd
    import polars as pl
    import pyarrow.dataset as ds

    data = base / "meshes" / "data"
    n = load_manifest(base / "meshes")["counts"]["kept"]
    assert len(pd.read_parquet(data)) == ds.dataset(data).count_rows() == n
    assert pl.read_parquet(data).height == n
    assert duckdb.connect().sql(f"SELECT count(*) FROM read_parquet('{data}')").fetchall() == [(n,)]
    datasets = pytest.importorskip("datasets")
    hf = datasets.load_dataset(
        "parquet", data_dir=str(data), split="train", cache_dir=str(tmp_path)
    )
    assert hf.num_rows == n


def test_the_rejects_table_reads_by_its_folder(train):
    import pandas as pd

    got = pd.read_parquet(train / "rejects")
    assert len(got) == read_rejects(train).num_rows > 0
    assert set(got["reason"]) == {"too_long"}


def test_iter_records(train, reference):
    _assert_same(_canon(iter_records(train)), reference)


def test_arrow_without_pandas_skips_the_import_and_keeps_interop(tmp_path):
    """The CLI and sandbox children spare pyarrow's lazy pandas import; pandas still works."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(
        f"""
        import sys
        from pathlib import Path
        import pyarrow as pa
        from bptdata.dataset.write import arrow_without_pandas, write_parquet_atomic
        arrow_without_pandas()
        write_parquet_atomic(pa.table({{"a": [1, 2]}}), Path({str(tmp_path / "t.parquet")!r}))
        assert "pandas" not in sys.modules
        import pandas as pd
        import pyarrow.parquet as pq
        df = pq.read_table({str(tmp_path / "t.parquet")!r}).to_pandas()
        assert df["a"].tolist() == [1, 2]
        assert pa.Table.from_pandas(df).num_rows == 2
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
