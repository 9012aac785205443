"""Sandbox children die with their parent, and only with it (not with the thread that asked)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

from bptdata.run.sandbox import Sandbox, SandboxPool

from ..conftest import ROOT


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


def test_a_child_dies_with_its_killed_parent(tmp_path):
    """A parent killed with SIGKILL takes its children at once (before, a child ran its call
    to the end: a whole unit, writing into a folder a resumed run may have finished)."""
    script = textwrap.dedent(
        """
        import os, sys, time
        from bptdata.run.sandbox import Sandbox
        box = Sandbox()
        box._start()
        print(box._proc.pid, flush=True)
        box.call(time.sleep, (60,), 120)
        """
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=env)
    child = int(proc.stdout.readline())
    assert _alive(child)
    time.sleep(0.3)  # the child is in its call
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    deadline = time.monotonic() + 5
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child)


def test_a_child_of_a_finished_thread_is_replaced_before_the_next_call():
    """The kernel's parent-death signal follows the forking thread: a child of a thread that
    has ended is being killed, so a sandbox replaces it before its next call (ingest's unit
    threads end before its commit borrows their children for rewrites: the first call found
    it dead), and a child otherwise stays, warm."""
    pool = SandboxPool()
    pids = []

    def work():
        with pool.borrow() as box:
            pids.append(box.call(os.getpid, (), 30).value)
            pids.append(box.call(os.getpid, (), 30).value)  # the same child, warm

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert pids[0] == pids[1]
    with pool.borrow() as box:
        fresh = box.call(os.getpid, (), 30).value
        assert fresh != pids[0] and box.call(os.getpid, (), 30).value == fresh
    deadline = time.monotonic() + 5
    while _alive(pids[0]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pids[0])  # the old one died with its thread
    pool.close()
    box = Sandbox()  # not from a pool: the same
    t = threading.Thread(target=lambda: pids.append(box.call(os.getpid, (), 30).value))
    t.start()
    t.join()
    assert box.call(os.getpid, (), 30).value not in (None, pids[-1])
    box.close()


def test_sigterm_to_a_child_costs_its_call_not_the_run():
    """The CLI turns SIGTERM into an exception (bptdata.cli.runner.resumable); a child must not
    inherit that: killed, its call is ``crashed`` and the next call gets a fresh child."""
    from bptdata.run.sandbox import Sandbox

    def stop(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        box = Sandbox()
        box._start()
        pid = box._proc.pid
        threading.Timer(0.5, os.kill, (pid, signal.SIGTERM)).start()
        out = box.call(time.sleep, (30,), 60)
        assert out.status == "crashed" and "SIGTERM" in out.detail, out
        assert box.call(os.getpid, (), 30).value != pid
        box.close()
    finally:
        signal.signal(signal.SIGTERM, previous)


def _death_signal(unit, *args):
    import ctypes

    got = ctypes.c_int(0)
    ctypes.CDLL(None).prctl(2, ctypes.byref(got))  # PR_GET_PDEATHSIG
    return {"unit": unit.index, "signal": got.value}


def test_engine_worker_processes_die_with_their_parent():
    """tokenize's worker processes (the local engine's pool) were left running after a
    SIGKILL of the run, writing into a folder a resumed run then held."""
    from bptdata.dataset.units import Unit
    from bptdata.run.engine import run_units

    got = run_units(_death_signal, [Unit(0, [0]), Unit(1, [1])], workers=2)
    assert [m["signal"] for m in got] == [signal.SIGKILL, signal.SIGKILL]


def _echo(x, progress):
    progress(0)
    return ("echo", x)


def _slow(seconds, progress):
    progress(0)
    time.sleep(seconds)
    return "late"


def test_an_interrupt_while_waiting_kills_the_child(monkeypatch):
    """A Ctrl-C while the parent waits for a supervised call (here: its second poll) takes the
    child with it, so that its result is never read as a later call's."""
    from multiprocessing.connection import Connection

    box = Sandbox()
    real_poll, polls = Connection.poll, []

    def poll(self, timeout=0.0):
        polls.append(timeout)
        if len(polls) == 2:
            raise KeyboardInterrupt
        return real_poll(self, timeout)

    try:
        box.supervise(_echo, (0,), 30)  # the child is up
        pid = box._proc.pid
        monkeypatch.setattr(Connection, "poll", poll)
        try:
            box.supervise(_slow, (2.0,), 30, check_every=0.05)
        except KeyboardInterrupt:
            pass
        else:
            raise AssertionError("the interrupt did not reach the caller")
        monkeypatch.setattr(Connection, "poll", real_poll)
        assert box._proc is None and not _alive(pid)
        assert box.supervise(_echo, (7,), 30)[0].value == ("echo", 7)
    finally:
        box.close()
