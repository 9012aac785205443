"""The output folder of a stage: claimed by one run at a time (:func:`claim_output`), checked
against the run's fingerprint (:func:`prepare_output`) and finished with its manifest, rejects
table and dataset card (:func:`finalize`, the one manifest writer)."""

from __future__ import annotations

import json
import os
import threading
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..errors import DatasetError
from .card import licence_files, write_card
from .layout import DATA_DIR, FORMAT, MANIFEST, REJECTS, REJECTS_DIR, UNITS_DIR
from .units import DoneMarker, done_units
from .write import (
    jsonable,
    rejects_table,
    write_bytes_atomic,
    write_json_atomic,
    write_parquet_atomic,
)


def _check_writable_here(out: Path) -> None:
    """Refuse ``out`` unless it is missing, empty, or a folder bptdata has begun a run in.

    A run deletes its own leftovers (``*.tmp``) and writes shards beside what is there: in
    any other folder (the input's, a home folder) it would delete and mix a user's files.
    """
    if not out.exists():
        return
    if not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")
    if (out / UNITS_DIR / "run.json").is_file():
        return
    ours = out / UNITS_DIR  # a run killed before it wrote run.json leaves this only
    for entry in out.iterdir():
        if (
            entry == ours
            and entry.is_dir()
            and all(p.name == LOCK or p.name.endswith(".tmp") for p in entry.iterdir())
        ):
            continue
        raise DatasetError(
            f"{out}: is not empty and holds no bptdata run (no {UNITS_DIR}/run.json), e.g. "
            f"{entry.name}; give a new or empty folder"
        )


#: the lock file a run holds in ``OUT/_units`` while it writes ``OUT``
LOCK = "lock"


@contextmanager
def claim_output(out: str | os.PathLike) -> Iterator[Path]:
    """Hold ``out`` for one run: a missing, empty or bptdata folder, locked for the ``with``
    block (a POSIX lock on ``OUT/_units/lock``, and within this process a set of the folders
    held), so that a second run on it is refused instead of mixing the two; a lock file a
    killed run left is free again (the kernel drops the lock with the process).

    Raises
    ------
    DatasetError
        When ``out`` is another kind of folder or file, or another run holds it.
    """
    import fcntl

    out = Path(out)
    _check_writable_here(out)
    try:
        (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    except (NotADirectoryError, FileExistsError) as exc:
        raise DatasetError(f"{out}: cannot be made a folder ({exc.strerror})") from None
    busy = DatasetError(
        f"{out}: another bptdata run is writing it; wait for it to end (or stop it) and run again"
    )
    key = os.path.realpath(out)
    with _CLAIMS_LOCK:  # a POSIX lock never conflicts within one process: this set does
        if key in _CLAIMS:
            raise busy
        _CLAIMS.add(key)
    try:
        fd = os.open(out / UNITS_DIR / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            try:  # a POSIX record lock, which a forked child does not inherit (a flock's
                # would stay held by the run's sandbox children after the run)
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise busy from None
            yield out
        finally:
            os.close(fd)  # (the lock with it)
    finally:
        with _CLAIMS_LOCK:
            _CLAIMS.discard(key)


_CLAIMS: set[str] = set()  # the folders claim_output holds in this process
_CLAIMS_LOCK = threading.Lock()


#: what a run's fingerprint holds, as a refusal names it
_FINGERPRINT_PARTS = {
    "kind": "the kind of dataset",
    "stage": "the stage",
    "bptdata_version": "the bptdata version",
    "columns": "the shard columns",
    "config": "the configuration (pipeline)",
    "inputs": "the input folders",
    "entries": "the input files (one added, removed, or changed in size or time)",
    "meshes_manifest_sha256": "the input meshes dataset",
}


def prepare_output(out: str | os.PathLike, fingerprint: dict, own: bool = False) -> Path:
    """Create ``out`` or check that it holds a run of the same configuration (for resume).

    ``own``: ``out`` is a folder of the run's own inside one it holds (ingest's stage, which a
    run killed while it removed it may leave without its run.json): not checked for being new,
    empty or bptdata's.

    Raises
    ------
    DatasetError
        When ``out`` holds a run with another configuration or input, or is a folder that is
        not empty and holds no bptdata run.
    """
    out = Path(out)
    if not own:
        _check_writable_here(out)
    (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    fp_path = out / UNITS_DIR / "run.json"
    want = jsonable(fingerprint)
    if fp_path.exists():
        try:
            have = json.loads(fp_path.read_text())
            if not isinstance(have, dict):
                raise ValueError("not a JSON object")
        except (OSError, UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError too
            raise DatasetError(
                f"{fp_path}: unreadable ({exc}); delete {out} and run again"
            ) from None
        if have != want:
            keys = [k for k in {**have, **want} if have.get(k) != want.get(k)]
            what = ", ".join(_FINGERPRINT_PARTS.get(k, k) for k in keys) or "its fingerprint"
            raise DatasetError(
                f"{out}: holds a run with another configuration or input: it differs in "
                f"{what}; use a new --out folder or delete this one"
            )
    else:
        write_json_atomic(want, fp_path)
    for folder in (out, out / UNITS_DIR, out / DATA_DIR, out / REJECTS_DIR):
        for tmp in folder.glob("*.tmp"):
            tmp.unlink()  # leftovers of a killed run
    return out


def finalize(
    out: str | os.PathLike,
    head: dict,
    num_units: int,
    markers: dict[int, DoneMarker] | None = None,
    *,
    schema: pa.Schema | None = None,
) -> dict:
    """Write the finished dataset's rejects table, ``manifest.json`` and ``README.md``.

    ``head`` holds what the stage says of itself: ``kind`` (``meshes`` or ``train``), ``stage``,
    ``config``, ``inputs``, optionally ``licences`` (of its inputs); ``format``,
    ``bptdata_version``, ``columns`` (from ``schema``, the shards'), ``counts``, ``shards``,
    ``rejects`` and the licence files found among the rejected inputs are added here, so every
    stage's manifest has the same keys. Timings are not in it, so its bytes are the same on every run. ``markers``: the
    done markers of ``out`` when the caller has them (else they are read).
    """
    out = Path(out)
    markers = done_units(out) if markers is None else markers
    missing = [i for i in range(num_units) if i not in markers]
    if missing:
        raise DatasetError(f"{out}: units {missing[:5]} not finished; re-run the same command")
    rej = rejects_table([r for i in range(num_units) for r in markers[i].rejects])
    (out / REJECTS_DIR).mkdir(exist_ok=True)
    rejects_sha256 = write_parquet_atomic(
        rej, out / REJECTS, row_group_size=4096, compress_strings=True
    )
    reasons: Counter = Counter()
    for m in markers.values():
        reasons.update(m.reasons)
    shards = [markers[i].shard for i in range(num_units) if markers[i].shard]
    names = {s["path"] for s in shards}
    for stale in out.glob(f"{DATA_DIR}/shard-*.parquet"):  # of a redone unit that keeps none
        if f"{DATA_DIR}/{stale.name}" not in names:
            stale.unlink()
    if schema is None:
        schema = pq.read_schema(out / shards[0]["path"]) if shards else pa.schema([])
    manifest = {"format": FORMAT, "bptdata_version": __version__, **head}
    manifest["columns"] = schema_columns(schema)
    seen = licence_files([r.source for m in markers.values() for r in m.rejects])
    manifest["licences"] = sorted({*head.get("licences", []), *seen})
    manifest["counts"] = {
        "discovered": sum(m.discovered for m in markers.values()),
        "kept": sum(m.kept for m in markers.values()),
        "rejected": sum(len(m.rejects) for m in markers.values()),
        "reasons": dict(sorted(reasons.items())),
    }
    manifest["shards"] = shards
    manifest["rejects"] = {"path": REJECTS, "rows": rej.num_rows, "sha256": rejects_sha256}
    manifest = jsonable(manifest)
    write_json_atomic(manifest, out / MANIFEST)
    write_card(out, manifest, schema, write_bytes_atomic)
    return manifest


def schema_columns(schema) -> list[dict]:
    """A shard schema as the manifest's ``columns``: ``[{"name", "type"}]``."""
    return [{"name": f.name, "type": str(f.type)} for f in schema]
