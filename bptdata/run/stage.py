"""The run lifecycle every stage shares: fingerprint, claim the output folder, prepare, skip the
done units, run the others, commit, write the manifest, finish.

A stage is a :class:`Stage`: it says what it is (``name``, ``kind``, ``schema``, ``config``),
what identifies its input (:meth:`Stage.identity`), its units and the function that runs one
(``unit_fn(unit, *unit_args(out))``, which writes the unit with
:func:`bptdata.dataset.units.write_unit` and returns its :class:`DoneMarker`). The other hooks
have defaults that a simple stage (tokenize) keeps; ingest overrides them for its staging
folder, its sandbox pool and its cross-unit de-duplication. :func:`run_stage` drives it.

Example
-------
>>> class Copy(Stage):  # doctest: +SKIP
...     name, kind, schema = "copy", "meshes", MESHES_SCHEMA
...     unit_fn = staticmethod(copy_unit)
>>> manifest = run_stage(Copy(...), "data/copy", workers=2)  # doctest: +SKIP
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa

from .. import __version__
from ..dataset.folder import claim_output, finalize, prepare_output
from ..dataset.units import DoneMarker, Unit, done_units, summed_cpu
from .engine import run_units


class Stage:
    """What a stage supplies to :func:`run_stage`; the methods' defaults suit a stage whose
    units write straight into the output folder.

    Attributes
    ----------
    name, kind : str
        The stage (``ingest``) and the kind of dataset it writes (``meshes``, ``train``).
    schema : pyarrow.Schema
        The shards' columns (recorded in the fingerprint and the manifest).
    config : dict
        Everything that decides the output's bytes (JSON-able).
    inputs : object
        What the manifest says the stage read (JSON-able).
    item : str
        What one unit item is, for the progress bar (``file``, ``mesh``).
    threads : bool
        Run local units in threads (a unit that only supervises a child process of its own).
    """

    name: str = ""
    kind: str = ""
    schema: pa.Schema = pa.schema([])
    config: dict = {}
    inputs: object = None
    item: str = "unit"
    threads: bool = False
    unit_fn: Callable[..., object]

    def units(self) -> list[Unit]:
        raise NotImplementedError

    def identity(self) -> dict:
        """Fingerprint parts beyond the stage, version, columns and config: what a resume
        must find unchanged in the input."""
        return {"inputs": self.inputs}

    def unit_args(self, out: Path) -> tuple:
        """The arguments after the unit of every ``unit_fn`` call."""
        return (str(out),)

    def prepare(self, out: Path, fingerprint: dict) -> dict[int, DoneMarker]:
        """The units a previous run finished (they are not run again)."""
        return done_units(out)

    def schedule(self, todo: list[Unit], workers: int) -> list[Unit]:
        """The order to run the units in (the output never depends on it)."""
        return sorted(todo, key=lambda u: u.index)

    @contextmanager
    def session(self) -> Iterator[Callable[[], None] | None]:
        """Held while the units run and commit; yields what stops the units in flight."""
        yield None

    def commit(
        self, out: Path, units: list[Unit], done: dict[int, DoneMarker], results: list
    ) -> dict[int, DoneMarker]:
        """Every unit's final marker, from those already done and what ``unit_fn`` returned."""
        return {**done, **{m.unit: m for m in results}}

    def head(self) -> dict:
        """Manifest keys of the stage's own, beyond kind, stage, config and inputs."""
        return {}

    def finish(self, out: Path) -> None:
        """After the manifest: remove what the run needed only while it ran."""


def run_stage(
    stage: Stage,
    out: str | os.PathLike,
    *,
    workers: int = 1,
    engine: str = "local",
    address: str | None = None,
) -> dict:
    """Run ``stage`` into the dataset folder ``out`` (resuming a killed run); return the manifest.

    Returns
    -------
    dict
        The manifest as written, plus ``timings`` (not on disk): ``cpu_s`` (CPU seconds per step,
        summed over the units, wherever they ran), ``driver_cpu_s`` and ``wall_s`` (this
        process's CPU and the wall clock, for ``units`` and ``commit``).

    Raises
    ------
    bptdata.dataset.DatasetError
        When ``out`` holds a run with another fingerprint, or another run holds it.
    """
    units = stage.units()
    fingerprint = {
        "stage": stage.name,
        "kind": stage.kind,
        "bptdata_version": __version__,  # a resume never mixes units of two bptdata versions
        "columns": stage.schema.names,  # nor two layouts of a shard
        "config": stage.config,
        **stage.identity(),
    }
    with claim_output(out):  # one run at a time writes a folder
        out = prepare_output(out, fingerprint)
        done = stage.prepare(out, fingerprint)
        todo = stage.schedule([u for u in units if u.index not in done], workers)
        with stage.session() as on_abort:
            wall, cpu = time.perf_counter(), time.process_time()
            results = run_units(
                stage.unit_fn,
                todo,
                stage.unit_args(out),
                workers=workers,
                engine=engine,
                address=address,
                desc=stage.name,
                unit=stage.item,
                total_items=sum(len(u.items) for u in todo),
                threads=stage.threads,
                on_abort=on_abort,
            )
            units_wall, units_cpu = time.perf_counter() - wall, time.process_time() - cpu
            wall, cpu = time.perf_counter(), time.process_time()
            final = stage.commit(out, units, done, results)
        head = {"kind": stage.kind, "stage": stage.name, "config": stage.config}
        head |= {"inputs": stage.inputs, **stage.head()}
        manifest = finalize(out, head, len(units), final, schema=stage.schema)
        stage.finish(out)
        commit_wall, commit_cpu = time.perf_counter() - wall, time.process_time() - cpu
    manifest["timings"] = {
        "cpu_s": summed_cpu(final),
        "driver_cpu_s": {"units": units_cpu, "commit": commit_cpu},
        "wall_s": {"units": units_wall, "commit": commit_wall},
    }
    return manifest
