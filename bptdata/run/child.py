"""The sandbox child's side (:mod:`bptdata.run.sandbox`): its serving loop, its memory
budget and its ties to the parent."""

from __future__ import annotations

import os
import signal
import sys
import time

_STATM: tuple | None = None  # (pid, fd, (st_dev, st_ino)) of /proc/self/statm, once per process


def _address_space() -> int:
    """Bytes of address space this process maps now (Linux; 0 where unknown)."""
    global _STATM
    for _ in range(2):
        try:
            if _STATM is None or _STATM[0] != os.getpid():  # /proc/self is bound when opened
                fd = os.open("/proc/self/statm", os.O_RDONLY)
                st = os.fstat(fd)
                _STATM = (os.getpid(), fd, (st.st_dev, st.st_ino))
            st = os.fstat(_STATM[1])
            if (st.st_dev, st.st_ino) != _STATM[2]:  # closed and its number reused elsewhere
                raise OSError("stale descriptor")
            return int(os.pread(_STATM[1], 64, 0).split()[0]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            _STATM = None  # open it again, once
    return 0


def memory_budget(max_memory_mb: int) -> None:
    """Limit this process to ``max_memory_mb`` MiB of address space beyond what it maps now.

    For a sandbox child, before each piece of untrusted work (a file): the work's own budget,
    whatever the process already holds (the parent's imports, torch maps gigabytes; the results
    of earlier files). 0 lifts the limit (bptdata's own work: writing a shard). Only the soft
    limit moves, so it can be raised again; where RLIMIT_AS is not available nothing happens.
    """
    try:
        import resource

        _, hard = resource.getrlimit(resource.RLIMIT_AS)
        soft = hard
        if max_memory_mb > 0:
            soft = _address_space() + max_memory_mb * 1024 * 1024
            if hard != resource.RLIM_INFINITY:
                soft = min(soft, hard)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    except (ImportError, ValueError, OSError):
        pass


def _fresh_stdio() -> None:
    """New sys.stdout / sys.stderr objects (and logging handlers on them) in a forked child.

    Another thread of the parent may hold the lock of a stream's buffer at the moment of the
    fork (a write blocked on a full pipe); the child would wait on it forever. Only the
    process's own streams (on descriptors 1 and 2) are remade, with their encoding and error
    handler; a stream the parent redirected in Python is left as it is.
    """
    import logging

    replaced = {}
    for name, fd in (("stdout", 1), ("stderr", 2)):
        old = getattr(sys, name)
        try:
            if old is None or old.fileno() != fd:
                continue
            new = open(  # noqa: SIM115
                fd, "w", encoding=old.encoding, errors=old.errors, closefd=False, buffering=1
            )
        except (OSError, ValueError, AttributeError):  # closed, or not a real stream
            continue
        setattr(sys, name, new)
        replaced[id(old)] = new
    if not replaced:
        return
    loggers = [logging.getLogger()] + [
        lg for lg in logging.Logger.manager.loggerDict.values() if isinstance(lg, logging.Logger)
    ]
    for lg in loggers:
        for h in lg.handlers:
            new = replaced.get(id(getattr(h, "stream", None)))
            if new is not None and isinstance(h, logging.StreamHandler):
                try:
                    h.setStream(new)
                except (AttributeError, ValueError):  # logging.lastResort reads sys.stderr
                    pass


def _flush_stdio() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except Exception:  # a closed or broken stream is not the call's failure
            pass


def die_with_parent(parent: int) -> None:
    """Have the kernel kill this child when its parent dies (Linux), and exit if it has.

    Else a child outlives a parent killed with SIGKILL (or by the OOM killer) until its call
    ends: a whole unit, with no timeout left to stop it, writing into a folder that a resumed
    run may have finished by then. The signal comes when the thread that forked the child ends
    (not the process): a sandbox replaces a child whose forking thread has ended before its
    next call (:meth:`Sandbox._drop_orphan`), and the engine's worker processes are forked by
    the thread that runs the units, for as long as it does.
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the pipe's EOF ends it after its call
        pass
    if os.getppid() != parent:  # it died before the prctl
        os._exit(1)


def serve(
    conn, parent_end, others, max_memory_mb: int, preload: tuple[str, ...], shared, parent: int
) -> None:
    """The sandbox child's loop: run the calls that come down ``conn`` until the parent goes.

    ``parent_end`` (this pipe's other end) and ``others`` (the parent's ends of its other
    children's pipes) are closed first, else a pipe never reports EOF when the parent dies.
    """
    import importlib

    die_with_parent(parent)
    parent_end.close()  # else the pipe never reports EOF when the parent closes or dies
    own = conn.fileno()
    for other in others:  # nor those of this process's other children
        if other.closed:
            continue
        if other.fileno() == own:  # a number the parent had closed, reused by this pipe
            continue  # (cannot happen while the parent closes under _START_LOCK; kept safe)
        try:
            other.close()
        except OSError:
            pass
    try:
        _fresh_stdio()
    except Exception:  # best effort: the old streams still work unless a lock was caught
        pass
    for name in preload:  # native modules map their code before the memory limit applies
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    memory_budget(max_memory_mb)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    # and SIGTERM kills (not the CLI's handler, bptdata.cli.runner.resumable): a child sent it dies
    # and costs its file (``crashed``), as any killed child
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    import faulthandler

    faulthandler.disable()  # a native crash is reported by the parent as `crashed`, once

    progress = _Reporter(shared)
    while True:
        try:
            kind, fn, batch = conn.recv()
        except (EOFError, OSError):
            return  # parent gone
        if kind == "supervise":  # one call that reports progress: fn(*args, progress)
            batch = [(*batch, progress)]
        for args in batch:  # one result per call, sent as soon as it is ready
            try:
                msg = ("ok", fn(*args))
            except MemoryError:
                msg = ("error", "MemoryError: over the memory limit")
            except BaseException as exc:  # report everything, keep serving
                msg = ("error", f"{type(exc).__name__}: {exc}")
            _flush_stdio()  # what the call printed is out before its result (and the child's
            try:  # end, which the parent's exit may cut short: daemons are terminated)
                conn.send(msg)
            except Exception as exc:  # an unpicklable result
                try:
                    conn.send(("error", f"result not sendable: {type(exc).__name__}: {exc}"))
                except OSError:
                    return


class _Reporter:
    """The ``progress`` a supervised call gets (:meth:`Sandbox.supervise`), in the child.

    ``progress(step)`` reports a step through shared memory (no syscall, no wake-up).
    """

    def __init__(self, shared):
        self._shared = shared

    def __call__(self, step: int) -> None:
        # the time first: a parent reading between the two stores sees the new time with the
        # old step, never a new step (maybe of a shorter timeout) with an old time
        self._shared[1] = time.monotonic()
        self._shared[0] = step
