"""How every ``bptdata`` command ends: one line for a failure, 130 or 143 for a signal.

:class:`OneLineErrors` turns any exception into the one line of
:func:`bptdata.errors.describe_error` (the traceback behind ``--debug`` or ``BPTDATA_DEBUG=1``);
:func:`resumable` stops a stage on Ctrl-C or SIGTERM with the way to go on.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import click

#: set (to anything but 0 or empty) to show a failing command's traceback
DEBUG_ENV = "BPTDATA_DEBUG"


def debugging() -> bool:
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


#: how a command goes on after a full disk, where more than re-running it
AGAIN = {
    "ingest": "run the same command again (it resumes from what is done)",
    "tokenize": "run the same command again (it resumes from what is done)",
    "train": "run the same command with --resume (it goes on from the last checkpoint)",
}


class OneLineErrors(click.Group):
    """A group whose commands end every failure in one line (bptdata.errors.describe_error),
    exit 1, no traceback unless ``--debug`` or BPTDATA_DEBUG=1."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.ClickException, click.Abort, KeyboardInterrupt):
            raise
        except SystemExit:
            raise
        except Exception as exc:
            if debugging():
                raise
            from ..errors import describe_error

            again = AGAIN.get(ctx.invoked_subcommand, "run the same command again")
            raise click.ClickException(describe_error(exc, again)) from exc


@contextmanager
def held_sigint() -> Iterator[None]:
    """Hold Ctrl-C while the block runs, then deliver it: trimesh's imports catch BaseException
    (an optional part that fails becomes a placeholder), so a Ctrl-C during them was lost and
    left part of trimesh broken. Python runs handlers in the main thread, so only there."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(frame))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
        if held:
            if callable(previous):  # Python's default raises KeyboardInterrupt here
                previous(signal.SIGINT, held[0])
            elif previous in (signal.SIG_DFL, None):
                signal.raise_signal(signal.SIGINT)


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, ``timeout``, a scheduler ending a job), stopped as Ctrl-C is."""


@contextmanager
def resumable(stage: str, hint: str = "run the same command again to resume") -> Iterator[None]:
    """Run a resumable stage: Ctrl-C or SIGTERM stops it (its children killed, what is done
    kept), says how to go on (``hint``), and exits 130 or 143 as shells expect."""
    previous, termed = None, []
    if threading.current_thread() is threading.main_thread():

        def stop(signum, frame):
            termed.append(signum)  # Ray turns the exception into a KeyboardInterrupt
            raise Terminated()

        previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    except KeyboardInterrupt as exc:
        term = (
            isinstance(exc, Terminated)
            or bool(termed)
            or getattr(exc, "signum", None) == signal.SIGTERM
        )
        what = "terminated" if term else "interrupted"
        click.echo(f"\n{stage} {what}: {hint}", err=True)
        sys.exit(143 if term else 130)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
