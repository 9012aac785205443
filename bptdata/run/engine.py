"""Run a stage's units: in a local process pool (default) or as Ray tasks.

Both engines call the same ``fn(unit, *args)``, which does the unit's work and writes its files
with :func:`bptdata.dataset.units.write_unit`; the engine only schedules and reports progress, so both
give identical shards.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait

from tqdm import tqdm

from ..dataset.units import Unit
from ..errors import EngineError
from .child import die_with_parent

ENGINES = ("local", "ray")
__all__ = ["ENGINES", "EngineError", "run_units"]


def run_units(
    fn: Callable[..., dict],
    units: Sequence[Unit],
    args: tuple = (),
    *,
    workers: int = 1,
    engine: str = "local",
    address: str | None = None,
    desc: str = "units",
    total_items: int | None = None,
    unit: str = "file",
    threads: bool = False,
    on_abort: Callable[[], None] | None = None,
) -> list:
    """Run ``fn(unit, *args)`` for every unit and return what it returned, in unit order.

    Progress goes to stderr in items (``len(unit.items)``) per second. ``threads``: the local
    engine runs ``fn`` in ``workers`` threads of this process instead of worker processes, for
    an ``fn`` that only supervises its own child process (ingest's sandbox) and so holds the GIL
    for little: no worker processes to start, and nothing pickled to them. ``on_abort``: called
    when the run stops early (a unit failed, Ctrl-C) before waiting for the units in flight,
    to make them end now (ingest kills its sandbox children).
    """
    if engine not in ENGINES:
        raise EngineError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    if address is not None and engine != "ray":
        raise EngineError(f"an address ({address}) is for the ray engine (--engine ray)")
    total = total_items if total_items is not None else sum(len(u.items) for u in units)
    bar = tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, disable=None)
    results: dict[int, object] = {}
    try:
        if engine == "ray":
            from .ray import run_units_ray

            for u, marker in run_units_ray(fn, units, args, workers=workers, address=address):
                results[u.index] = marker
                bar.update(len(u.items))
        elif workers <= 1:
            for u in units:
                results[u.index] = fn(u, *args)
                bar.update(len(u.items))
        else:
            if threads:
                pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="bptdata-unit")
            else:
                # the workers are non-daemonic, so a unit may run its own supervised child
                pool = ProcessPoolExecutor(
                    max_workers=workers,
                    mp_context=_context(),
                    initializer=die_with_parent,  # not left running after a SIGKILL
                    initargs=(os.getpid(),),
                )
            with pool:
                futures = {pool.submit(fn, u, *args): u for u in units}
                pending = set(futures)
                try:
                    while pending:
                        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in finished:
                            u = futures[fut]
                            results[u.index] = fut.result()
                            bar.update(len(u.items))
                except BaseException:
                    for fut in pending:
                        fut.cancel()  # the queued units never start
                    if on_abort is not None:
                        on_abort()
                    raise
    finally:
        bar.close()
    return [results[u.index] for u in units]


def _context():
    """The local pool's start method: fork keeps start-up cheap, but not in a process that has
    started Ray (a notebook, a test session): a forked child holds copies of Ray's client
    threads and sockets and crashes when a garbage collection tears them down; spawn."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return mp.get_context("spawn")
    return mp.get_context("fork")
