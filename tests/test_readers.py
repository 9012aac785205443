"""Training shards read the same with pyarrow, pandas, polars, DuckDB, Hugging Face and our reader."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from bptdata.dataset import iter_records, shard_paths
from bptdata.tokenize import tokenize_dataset

from .mesh_fixtures import synthetic_dataset

COLUMNS = ["uid", "source", "tokens", "num_tokens", "num_faces", "num_vertices", "ratio"]
ARRAYS = {"vertices": np.int16, "faces": np.int32, "points": np.float32, "normals": np.float32}


@pytest.fixture(scope="module")
def train(tmp_path_factory):
    base = tmp_path_factory.mktemp("readers")
    meshes = synthetic_dataset(base / "meshes", 12, shard_rows=5)
    out = base / "train"
    tokenize_dataset(meshes, out, max_len=0, num_points=300, shard_rows=4, row_group_rows=2)
    return out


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


def test_pandas(train, reference):
    import pandas as pd

    df = pd.concat([pd.read_parquet(p) for p in shard_paths(train)], ignore_index=True)
    _assert_same(_canon(df.to_dict("records")), reference)


def test_polars(train, reference):
    import polars as pl

    df = pl.read_parquet([str(p) for p in shard_paths(train)])
    _assert_same(_canon(df.to_dicts()), reference)


def test_duckdb(train, reference):
    import duckdb

    con = duckdb.connect()
    rel = con.sql(
        "SELECT * EXCLUDE (filename, file_row_number) FROM read_parquet("
        f"'{train}/shard-*.parquet', filename = true, file_row_number = true) "
        "ORDER BY filename, file_row_number"
    )
    names = rel.columns
    _assert_same(_canon(dict(zip(names, row)) for row in rel.fetchall()), reference)


def test_hugging_face_datasets(train, reference, tmp_path):
    datasets = pytest.importorskip("datasets")
    ds = datasets.load_dataset(
        "parquet", data_files=f"{train}/shard-*.parquet", split="train", cache_dir=str(tmp_path)
    )
    assert ds.num_rows == len(reference)
    _assert_same(_canon(ds), reference)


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
        from bptdata.units import arrow_without_pandas, write_parquet_atomic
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
