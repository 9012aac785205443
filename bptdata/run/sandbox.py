"""A supervised child process for work that may crash or hang (native mesh libraries).

:class:`Sandbox` keeps one forked child and sends it ``fn(*args)`` calls over a pipe
(:func:`get_sandbox` gives each thread its own; a :class:`SandboxPool` lends them to threads,
so that later work reuses warm children). A call that runs past its timeout gets the child killed (``timeout``); a child that
dies (a segfault or abort in native code, the memory limit) gives ``crashed``. Either way the
next call starts a fresh child, so one bad file costs one file. Forking once per worker, not per
file, keeps the cost per call small: :meth:`Sandbox.map` streams a batch of calls whose results
come back as each is ready; :meth:`Sandbox.supervise` runs one long call that reports its
progress, each report restarting the clock, so that the caller learns which step crashed or hung
without the results of the others crossing the pipe.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from .child import serve


class SandboxStopped(RuntimeError):
    """A sandbox was asked to start while its pool is stopping (:meth:`SandboxPool.stop`)."""


@dataclass
class Outcome:
    """How a sandboxed call ended: ``status`` is ``ok``, ``error``, ``timeout`` or ``crashed``."""

    status: str
    value: Any = None
    detail: str = ""


def _signal_name(code: int | None) -> str:
    if code is None:
        return "unknown exit"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


class Sandbox:
    """One persistent forked child running calls with a hard wall-clock timeout.

    Parameters
    ----------
    max_memory_mb : int
        Address space (``RLIMIT_AS``) the child may map beyond what it inherits at fork; 0 for
        no limit. The work can move it with :func:`~bptdata.run.child.memory_budget`.
    preload : tuple of str
        Modules the child imports before the limit applies (native extensions need room to map).
    stopping : threading.Event, optional
        While set, no child starts (:class:`SandboxStopped`); a pool's, for an interrupted run.
    """

    def __init__(
        self,
        max_memory_mb: int = 0,
        preload: tuple[str, ...] = (),
        stopping: threading.Event | None = None,
    ):
        self.max_memory_mb = max_memory_mb
        self.preload = tuple(preload)
        self.stopping = stopping
        self._proc = None
        self._conn = None
        self._shared = None
        self.restarts = 0
        self.forked_by: threading.Thread | None = None  # the thread that forked the child
        _ALL_BOXES.add(self)

    def _start(self) -> None:
        ctx = mp.get_context("fork")
        # one start at a time: a fork from another thread between making these pipes and
        # closing the child's ends here would leak them into that child, and then neither
        # EOF (a crash) nor the process sentinel (join) would be seen
        with _START_LOCK:
            if self.stopping is not None and self.stopping.is_set():
                raise SandboxStopped("sandboxes are stopping (the run was interrupted)")
            parent, child = ctx.Pipe(duplex=True)
            shared = ctx.RawArray("d", 2)  # progress: the last step and when it was reached
            others = [b._conn for b in _ALL_BOXES if b._conn is not None]
            args = (child, parent, others, self.max_memory_mb, self.preload, shared, os.getpid())
            proc = ctx.Process(target=serve, args=args, daemon=True)
            proc.start()
            child.close()
            self._proc, self._conn, self._shared = proc, parent, shared
            # the kernel kills the child when this thread ends (die_with_parent)
            self.forked_by = threading.current_thread()

    def _drop_orphan(self) -> None:
        """Replace a child whose forking thread has ended: the kernel kills it then
        (:func:`die_with_parent`), maybe while a call is under way (ingest's commit borrows
        the children its unit threads forked)."""
        forker = self.forked_by
        if self._proc is not None and forker is not None and not forker.is_alive():
            self._kill()

    def _kill(self) -> None:
        if self._proc is not None:
            if self._proc.is_alive():
                self._proc.kill()
            self._proc.join(5)
            _close_conn(self._conn)
            self._proc = self._conn = None
            self.restarts += 1

    def close(self, wait: bool = True) -> None:
        """Stop the child (it also exits by itself when this process goes away).

        The child exits when its pipe closes; ``wait=False`` does not wait for that (an idle
        child is gone within milliseconds; multiprocessing reaps it at the next start or exit).
        """
        if self._proc is not None:
            _close_conn(self._conn)  # closing twice is harmless
            if wait:
                self._proc.join(1)
                if self._proc.is_alive():
                    self._proc.kill()
                    self._proc.join(1)
            self._proc = self._conn = None

    def call(self, fn, args: tuple, timeout: float) -> Outcome:
        """Run ``fn(*args)`` in the child; never raises for what happens inside it.

        ``fn`` must be a module-level function (it is pickled by name).
        """
        return next(self.map(fn, [args], timeout))

    def map(self, fn, batch: list[tuple], timeout: float) -> Iterator[Outcome]:
        """Run ``fn(*args)`` for each ``args`` of ``batch`` in order, yielding an Outcome each.

        The whole batch goes to the child in one message and results stream back, so the child
        never waits for the parent between calls. Each call has its own ``timeout`` (seconds
        from the previous result); after a timeout or a crash the rest of the batch goes to a
        fresh child.
        """
        pending = list(batch)
        self._drop_orphan()
        try:
            yield from self._stream(fn, pending, timeout)
        finally:
            if pending:  # the caller stopped early: the child is still busy with the rest
                self._kill()

    def _stream(self, fn, pending: list, timeout: float) -> Iterator[Outcome]:
        while pending:
            if self._proc is None or not self._proc.is_alive():
                if self._proc is not None:
                    self._kill()
                self._start()
            try:
                self._conn.send(("map", fn, pending))
            except (OSError, BrokenPipeError) as exc:
                code = self._proc.exitcode
                self._kill()
                yield Outcome("crashed", detail=f"child gone ({exc}; {_signal_name(code)})")
                pending.pop(0)
                continue
            while pending:
                if not self._conn.poll(timeout):
                    self._kill()
                    yield Outcome("timeout", detail=f"no result within {timeout:g} s; child killed")
                    pending.pop(0)
                    break
                try:
                    status, value = self._conn.recv()
                except (EOFError, OSError):
                    self._proc.join(5)
                    code = self._proc.exitcode
                    self._kill()
                    yield Outcome("crashed", detail=f"worker child {_signal_name(code)}")
                    pending.pop(0)
                    break
                pending.pop(0)
                if status == "ok":
                    yield Outcome("ok", value)
                else:
                    yield Outcome("error", detail=value)

    def supervise(
        self, fn, args: tuple, timeout, check_every: float | None = None
    ) -> tuple[Outcome, int | None]:
        """Run ``fn(*args, progress)`` in the child; return its Outcome and the last progress.

        ``progress(step)`` (an int >= 0) tells the parent the call reached ``step``, through
        shared memory (no message, no wake-up); the call times out when ``timeout`` seconds
        pass without a report or a result (``timeout`` may be a function of the last step, None
        before any). The parent looks at the progress at least every ``check_every`` seconds
        (default: ``timeout``, or its value before any step): with a step-dependent timeout,
        pass the shortest. The second value returned is the last step reported (None before
        any): where a call that timed out or crashed was. An exception out of this call
        (Ctrl-C) kills the child first.
        """
        limit = timeout if callable(timeout) else (lambda _step: timeout)
        if check_every is None:
            check_every = limit(None)
        self._drop_orphan()
        if self._proc is None or not self._proc.is_alive():
            if self._proc is not None:
                self._kill()
            self._start()
        shared = self._shared
        shared[0], shared[1] = -1.0, time.monotonic()

        def step() -> int | None:
            return None if shared[0] < 0 else int(shared[0])

        try:  # a Ctrl-C anywhere in the call (a helper's frame: a signal taken at a loop's
            # back-edge escapes a try around the loop itself on Python 3.11, cpython#108214)
            return self._supervised(fn, args, limit, check_every, shared, step)
        except BaseException:  # the child, still in the call, would send this call's
            self._kill()  # result as the next call's
            raise

    def _supervised(self, fn, args, limit, check_every, shared, step):
        """The body of :meth:`supervise` once the child is up: send the call, then wait."""
        try:
            self._conn.send(("supervise", fn, args))
        except (OSError, BrokenPipeError) as exc:
            code = self._proc.exitcode
            self._kill()
            return Outcome("crashed", detail=f"child gone ({exc}; {_signal_name(code)})"), step()
        while True:
            seconds = limit(step())
            deadline = shared[1] + seconds  # the last report restarts the clock
            wait = deadline - time.monotonic()
            if wait <= 0:
                self._kill()
                detail = f"no progress within {seconds:g} s; child killed"
                return Outcome("timeout", detail=detail), step()
            if not self._conn.poll(min(wait, check_every)):
                continue
            try:
                status, value = self._conn.recv()
            except (EOFError, OSError):
                self._proc.join(5)
                code = self._proc.exitcode
                self._kill()
                return Outcome("crashed", detail=f"worker child {_signal_name(code)}"), step()
            if status == "ok":
                return Outcome("ok", value), step()
            return Outcome("error", detail=value), step()


def _close_conn(conn) -> None:
    """Close a parent-side pipe end with no fork in between (forks hold ``_START_LOCK``).

    ``Connection.close`` closes the descriptor and then forgets its number; a child forked
    between the two (from another thread) would close that number again, which by then may be
    its own new pipe: it died at start-up and the unit failed (about one run in ten with 3
    workers and files that crash their child).
    """
    with _START_LOCK:
        conn.close()


_SANDBOXES: dict[tuple, Sandbox] = {}  # get_sandbox's, by (pid, thread, settings)
_ALL_BOXES: weakref.WeakSet = weakref.WeakSet()  # every Sandbox of this process
_POOLS: dict[tuple, SandboxPool] = {}  # sandbox_pool's, by (pid, name, settings)
#: held while a child is forked; reentrant, since a garbage-collected generator of ``map`` may
#: close its pipe (``_kill``) inside ``_start``'s own fork, in the same thread
_START_LOCK = threading.RLock()


_POOLS_LOCK = threading.Lock()


def get_sandbox(max_memory_mb: int = 0, preload: tuple[str, ...] = ()) -> Sandbox:
    """This thread's sandbox (one per process, thread and settings; a fork gets its own)."""
    key = (os.getpid(), threading.get_ident(), max_memory_mb, tuple(preload))
    box = _SANDBOXES.get(key)
    if box is None:
        box = _SANDBOXES[key] = Sandbox(max_memory_mb, preload)
    return box


def close_sandboxes() -> None:
    """Stop the children of this process's :func:`get_sandbox` sandboxes."""
    for key in [k for k in _SANDBOXES if k[0] == os.getpid()]:
        _SANDBOXES.pop(key).close()


class SandboxPool:
    """Sandboxes that threads borrow for a while; later work reuses warm children.

    One pool per run (:func:`sandbox_pool`), so that two runs in one process never stop or
    close each other's children.
    """

    def __init__(self, max_memory_mb: int = 0, preload: tuple[str, ...] = ()):
        self.max_memory_mb = max_memory_mb
        self.preload = tuple(preload)
        self._idle: list[Sandbox] = []
        self._all: list[Sandbox] = []
        self._lock = threading.Lock()
        self._stopping = threading.Event()

    @contextmanager
    def borrow(self) -> Iterator[Sandbox]:
        """A sandbox of the pool for the ``with`` block (thread-safe)."""
        with self._lock:
            box = self._idle.pop() if self._idle else None
            if box is None:
                box = Sandbox(self.max_memory_mb, self.preload, self._stopping)
                self._all.append(box)
        try:
            yield box
        finally:
            with self._lock:
                self._idle.append(box)

    def stop(self) -> None:
        """Kill the pool's children now; no new one starts until :meth:`close`.

        For an interrupted run: the threads supervising children see them die, and what they
        would retry fails with :class:`SandboxStopped` instead of starting another child.
        """
        self._stopping.set()
        with _START_LOCK:  # a child being forked now is killed too
            for box in list(self._all):
                proc = box._proc
                if proc is not None and proc.is_alive():
                    proc.kill()

    def close(self, wait: bool = True) -> None:
        """Stop the pool's children; ``wait=False`` for idle ones (see :meth:`Sandbox.close`)."""
        with self._lock:
            boxes, self._all, self._idle = self._all, [], []
        for box in boxes:  # every child sees EOF first, so that they exit side by side
            if box._conn is not None:
                _close_conn(box._conn)
        for box in boxes:
            box.close(wait)
        self._stopping.clear()


def sandbox_pool(
    name: str, max_memory_mb: int = 0, preload: tuple[str, ...] = (), create: bool = True
) -> SandboxPool | None:
    """This process's pool ``name`` with these settings (made on first use; a fork gets its own).

    ``create=False``: None when there is none.
    """
    key = (os.getpid(), name, max_memory_mb, tuple(preload))
    with _POOLS_LOCK:
        pool = _POOLS.get(key)
        if pool is None and create:
            pool = _POOLS[key] = SandboxPool(max_memory_mb, preload)
        return pool


def close_pool(pool: SandboxPool, wait: bool = True) -> None:
    """Close ``pool`` and forget it (the next :func:`sandbox_pool` of its name makes a new one)."""
    with _POOLS_LOCK:
        for key in [k for k, v in _POOLS.items() if v is pool]:
            del _POOLS[key]
    pool.close(wait)
