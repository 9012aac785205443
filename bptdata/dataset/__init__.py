"""Dataset folders, in one place: where their files are (:mod:`.layout`), reading them
(:mod:`.read`), writing them atomically (:mod:`.write`), a stage's units (:mod:`.units`), the
folder's lifecycle and its one manifest writer (:mod:`.folder`), and the dataset card
(:mod:`.card`). The stages drive them through :mod:`bptdata.run.stage`.

Example
-------
>>> from bptdata.dataset import iter_records, load_record
>>> for row in iter_records("data/train", columns=["uid", "tokens"]):  # doctest: +SKIP
...     row["tokens"].shape
"""

from ..errors import DatasetError
from .layout import (
    MANIFEST,
    ROW_GROUP_ROWS,
    load_manifest,
    manifest_sha256,
    rejects_path,
    sha256_file,
    shard_file,
    shard_paths,
)
from .read import (
    ARRAY_DTYPES,
    columns_of,
    damaged,
    file_digest,
    iter_batches,
    iter_mesh_records,
    iter_records,
    load_record,
    mesh_records,
    read_rejects,
    read_rows,
    rows_of,
    verify_dataset,
    verify_shard,
)

__all__ = [
    "ARRAY_DTYPES",
    "DatasetError",
    "MANIFEST",
    "ROW_GROUP_ROWS",
    "columns_of",
    "damaged",
    "file_digest",
    "iter_batches",
    "iter_mesh_records",
    "iter_records",
    "load_manifest",
    "load_record",
    "manifest_sha256",
    "mesh_records",
    "read_rejects",
    "read_rows",
    "rejects_path",
    "rows_of",
    "sha256_file",
    "shard_file",
    "shard_paths",
    "verify_dataset",
    "verify_shard",
]
