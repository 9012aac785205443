"""The dataset card: ``README.md`` with the Hugging Face hub's metadata block, from the manifest.

The block names two configs, ``default`` (the rows, ``data/*.parquet``) and ``rejects``
(``rejects/*.parquet``), so ``datasets.load_dataset(FOLDER)`` reads the rows alone; the
features are those ``datasets.Features.from_arrow_schema`` gives for the shard and rejects
schemas (a test checks it), and the licence is that of the inputs as far as bptdata knows it: the licence files
found among them (manifest ``licences``), else ``unknown``.
"""

from __future__ import annotations

import re
from pathlib import Path

import pyarrow as pa

from ..schema import REJECT_SCHEMA
from .layout import CARD, DATA_DIR, REJECTS_DIR

#: file names taken for a licence when found among the inputs (then rejected as not a mesh)
LICENCE_NAME = re.compile(r"^(licen[cs]e|copying|copyright)([._-].*)?$", re.I)

_KIND_TEXT = {
    "meshes": "quantized meshes with their metrics (`bptdata ingest`)",
    "train": "BPT token sequences with surface points (`bptdata tokenize`)",
}


def licence_files(sources: list[str]) -> list[str]:
    """The sources whose file name says it is a licence (``LICENSE``, ``COPYING.txt``...)."""
    return sorted({s for s in sources if LICENCE_NAME.match(s.rsplit("/", 1)[-1])})


def feature_yaml(type_: pa.DataType, indent: str) -> list[str]:
    """The hub's YAML for one Arrow type (the lines after ``- name: ...``)."""
    if pa.types.is_list(type_) or pa.types.is_fixed_size_list(type_):
        value = type_.value_type
        if pa.types.is_list(value) or pa.types.is_fixed_size_list(value):
            lines = [f"{indent}list:", *feature_yaml(value, indent + "  ")]
        else:
            lines = [f"{indent}list: {_dtype(value)}"]
        if pa.types.is_fixed_size_list(type_):
            lines.append(f"{indent}length: {type_.list_size}")
        return lines
    return [f"{indent}dtype: {_dtype(type_)}"]


#: Arrow's type names that the hub spells otherwise
_HUB_DTYPES = {"halffloat": "float16", "float": "float32", "double": "float64"}


def _dtype(type_: pa.DataType) -> str:
    return _HUB_DTYPES.get(str(type_), str(type_))


def card_text(manifest: dict, schema: pa.Schema) -> str:
    """The README.md of a finished dataset folder."""
    licences = manifest.get("licences") or []
    lines = ["---", "configs:"]
    for name, folder in (("default", DATA_DIR), ("rejects", REJECTS_DIR)):
        lines += [f"- config_name: {name}", "  data_files:", "  - split: train"]
        lines += [f"    path: {folder}/*.parquet"]
    lines.append("dataset_info:")
    for name, columns in (("default", schema), ("rejects", REJECT_SCHEMA)):
        lines += [f"- config_name: {name}", "  features:"]
        for f in columns:
            lines.append(f"  - name: {f.name}")
            lines += feature_yaml(f.type, "    ")
    lines.append(f"license: {'other' if licences else 'unknown'}")
    lines += ["tags:", "- 3d", "- mesh", "- bpt", "---", ""]
    c = manifest["counts"]
    kind = manifest.get("kind", "")
    lines += [
        f"# A bptdata {kind} dataset",
        "",
        f"{_KIND_TEXT.get(kind, kind)}: {c['kept']} rows in {len(manifest['shards'])} "
        f"shard(s) under `{DATA_DIR}/`, {c['rejected']} rejected inputs in `{REJECTS_DIR}/` "
        f"(of {c['discovered']}). Made by bptdata {manifest.get('bptdata_version')}; "
        "`manifest.json` holds the configuration, the inputs and every shard's sha256.",
        "",
        "Read the rows by the folder's path:",
        "",
        "```python",
        'pandas.read_parquet("DIR/data")            # or pyarrow.dataset.dataset, polars',
        'datasets.load_dataset("DIR")                # the default config: the rows alone',
        "```",
        "",
        "## Licence",
        "",
    ]
    if licences:
        lines.append("The inputs came with these licence files (paths under their input roots):")
        lines += [""] + [f"- `{p}`" for p in licences]
    else:
        lines.append("Unknown: no licence file was found among the inputs.")
    lines += ["", f"Rejects by reason: {_reasons(c.get('reasons', {}))}.", ""]
    return "\n".join(lines)


def _reasons(reasons: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) or "none"


def write_card(out: Path, manifest: dict, schema: pa.Schema, write) -> None:
    """Write ``out/README.md`` with ``write(bytes, path)`` (an atomic writer)."""
    write(card_text(manifest, schema).encode(), Path(out) / CARD)
