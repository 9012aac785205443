"""Run a stage's units as Ray tasks: the same ``fn(unit, *args)`` the local engine calls.

Each task calls ``fn(unit, *args)``, which writes the unit's shard, rejects and done marker with
:func:`bptdata.dataset.units.write_unit` into the stage's output folder, and returns the marker. Ray only
schedules; the bytes a unit writes depend on the unit alone, so the shards equal the local
engine's.

On a cluster of several machines every worker writes into the output folder itself, so ``--out``
(and the input folders) must be on a filesystem that every node mounts at the same path (NFS,
Lustre, a cloud file store...), given as an absolute path; every node also needs the same version
of bptdata installed. See docs/ray.md.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence

from ..dataset.units import Unit
from ..errors import EngineError

#: object store of a Ray instance started here: tasks pass only unit lists and small markers
LOCAL_OBJECT_STORE_BYTES = 128 << 20


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise EngineError(
            f"--engine ray needs Ray ({exc}): pip install 'bptdata[ray]' (or pip install ray)"
        ) from exc
    return ray


def _call_unit(fn: Callable[..., dict], unit: Unit, args: tuple) -> dict:
    """What one Ray task runs (module level, so workers import it by name)."""
    return fn(unit, *args)


def remove_temp_dir(path: str, wait_s: float = 10.0) -> None:
    """Remove a Ray temporary folder, retrying while Ray's exiting processes still write to it."""
    import time

    deadline = time.monotonic() + wait_s
    while True:
        shutil.rmtree(path, ignore_errors=True)
        if not os.path.exists(path) or time.monotonic() > deadline:
            return
        time.sleep(0.25)


def _token_auth_env() -> Callable[[], None]:
    """Send this machine's Ray token, if it has one, when connecting to a running cluster.

    ``ray start --head`` turns token authentication on when it finds a token (Ray >= 2.52), but
    a driver that connects with ``RAY_AUTH_MODE`` unset sends none and is refused. Sending a
    token to a cluster without authentication is harmless, so when a token exists
    (``RAY_AUTH_TOKEN``, ``RAY_AUTH_TOKEN_PATH`` or ``~/.ray/auth_token``) and the mode is unset,
    ``RAY_AUTH_MODE=token`` is set while connected. Returns a function that undoes it.
    """
    if "RAY_AUTH_MODE" in os.environ:
        return lambda: None
    have = os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH")
    if not have and not os.path.exists(os.path.expanduser("~/.ray/auth_token")):
        return lambda: None
    os.environ["RAY_AUTH_MODE"] = "token"
    _refresh_ray_config()

    def undo() -> None:
        os.environ.pop("RAY_AUTH_MODE", None)
        _refresh_ray_config()

    return undo


def _refresh_ray_config() -> None:
    """Make Ray re-read its configuration from the environment (it caches it at import)."""
    try:
        from ray._raylet import Config

        Config.initialize("")
    except Exception:  # noqa: BLE001 - a Ray without it reads the environment at connect time
        pass


_CLUSTER_VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


@contextlib.contextmanager
def _loopback_only():
    """While starting a private local instance, keep it on 127.0.0.1.

    On Linux Ray advertises the machine's routable address even for a single-machine instance;
    with this variable at ``0`` it binds and connects over loopback only (as it does on macOS
    and Windows). Ray reads it at import and Ray's processes inherit it at start; both are put
    back afterwards so a later connection to a real cluster advertises a reachable address.
    """
    before = os.environ.get(_CLUSTER_VAR)
    os.environ.setdefault(_CLUSTER_VAR, "0")
    constants, saved = None, None
    if os.environ[_CLUSTER_VAR] == "0":
        try:
            from ray._private import ray_constants as constants

            saved = constants.ENABLE_RAY_CLUSTER
            constants.ENABLE_RAY_CLUSTER = False
        except Exception:  # noqa: BLE001 - a Ray without the constant
            constants = None
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(_CLUSTER_VAR, None)
        if constants is not None:
            constants.ENABLE_RAY_CLUSTER = saved


def _init(ray, **kwargs) -> None:
    """``ray.init``, keeping this process's own SIGTERM handler where it has one.

    Ray installs its own in the driver; ``bptdata ingest`` and ``tokenize`` have theirs
    (:func:`bptdata.cli.runner.resumable`: stop the run, say how to resume, exit 143), which Ray's
    replaced (a dump of Ray's, exit 15). Without one of ours, Ray's stays.
    """
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None
    ray.init(**kwargs)
    if callable(previous):
        signal.signal(signal.SIGTERM, previous)


def start_local_ray(workers: int) -> str:
    """Start a Ray instance on this machine with ``workers`` CPUs; return its temporary folder.

    The dashboard is off, worker output is not forwarded to this process, the object store is
    small (:data:`LOCAL_OBJECT_STORE_BYTES`), and Ray's session files go to a fresh folder under
    the system temp dir (short, as Ray's socket paths must be) that the caller removes after
    ``ray.shutdown()`` (:func:`remove_temp_dir`).
    """
    ray = _import_ray()
    # Ray's unix socket paths must stay under 107 bytes: keep the folder name short
    tmp = tempfile.mkdtemp(prefix="bptray-", dir="/tmp" if os.path.isdir("/tmp") else None)
    try:
        with _loopback_only():
            _init(
                ray,
                num_cpus=workers,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.ERROR,
                object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                _temp_dir=tmp,
            )
    except BaseException:
        remove_temp_dir(tmp)
        raise
    return tmp


def run_units_ray(
    fn: Callable[..., dict],
    units: Sequence[Unit],
    args: tuple = (),
    *,
    workers: int = 1,
    address: str | None = None,
) -> Iterator[tuple[Unit, dict]]:
    """Run ``fn(unit, *args)`` for every unit as a Ray task; yield ``(unit, marker)`` as they finish.

    Parameters
    ----------
    fn : callable
        A module-level function (workers import it by name) that does one unit's work, writes
        its files and returns its done marker; the same function the local engine calls.
    units : sequence of Unit
        The units to run; they are submitted in order.
    args : tuple
        Extra arguments of ``fn``, shipped to the cluster once (``ray.put``).
    workers : int
        Most tasks in flight at once; also the CPU count of a Ray instance started here.
    address : str or None
        None: reuse this process's Ray connection if it has one, else start a local Ray
        instance (and shut it down when done). An address (``"auto"``, ``"HOST:6379"``,
        ``"ray://HOST:10001"``): connect to that running cluster and disconnect when done.

    Yields
    ------
    (Unit, dict)
        Each unit with the marker ``fn`` returned, in completion order.

    Raises
    ------
    Exception
        The first exception a unit raised (the original type, chained to Ray's error); the
        units still in flight are cancelled. Finished units keep their files, so the same
        command run again resumes.
    """
    ray = _import_ray()
    workers = max(1, int(workers))
    owned = False
    tmp = None
    undo_auth = None
    if ray.is_initialized():
        if address is not None:
            raise RuntimeError(
                f"Ray is already connected in this process; cannot connect to {address!r} too"
            )
    elif address is None:
        tmp = start_local_ray(workers)
        owned = True
    else:
        undo_auth = _token_auth_env()
        try:
            _init(ray, address=address, log_to_driver=False, logging_level=logging.ERROR)
        except BaseException:
            undo_auth()
            raise
        owned = True

    pending: dict = {}
    try:
        task = ray.remote(num_cpus=1)(_call_unit)
        fn_ref = ray.put(fn)
        args_ref = ray.put(tuple(args))
        todo = list(units)
        todo.reverse()  # pop() from the end submits in unit order
        while todo or pending:
            while todo and len(pending) < workers:
                u = todo.pop()
                pending[task.remote(fn_ref, u, args_ref)] = u
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                u = pending.pop(ref)
                try:
                    marker = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    cause = getattr(exc, "cause", None)
                    if isinstance(cause, Exception):
                        raise cause from exc
                    raise
                yield u, marker
    finally:
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - best effort on the way out
                pass
        if owned:
            ray.shutdown()
        if undo_auth is not None:
            undo_auth()
        if tmp is not None:
            remove_temp_dir(tmp)
