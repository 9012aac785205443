"""One line for every failure a command ends with: the path, the problem, what to do.

The CLI ends every command through :func:`describe_error`: OS errors (a read-only or full
disk, a permission, a missing file), damaged datasets and checkpoints, and bad configuration
become one line naming the path; anything else is named as an internal error, with the
traceback behind ``--debug`` (or ``BPTDATA_DEBUG=1``).
"""

from __future__ import annotations

import errno


class DatasetError(Exception):
    """A dataset folder that cannot be read or resumed; the message says which and why."""


class EngineError(RuntimeError):
    """An engine that cannot run here (an unknown name, Ray not installed)."""


#: what to do after each kind of OS error, by errno
_OS_ADVICE = {
    errno.EROFS: "read-only file system; give a folder on a writable disk",
    errno.EACCES: "permission denied; give an --out you may write, or change its permissions",
    errno.EPERM: "operation not permitted; give an --out you may write",
    errno.ENOSPC: "no space left on device; free some space and {again}",
    errno.EDQUOT: "disk quota exceeded; free some space and {again}",
    errno.ENOENT: "no such file or folder",
    errno.ENOTDIR: "a path component is not a folder",
    errno.EISDIR: "is a folder, not a file",
}


def named(exc: OSError, path) -> OSError:
    """``exc`` with ``path`` as its file name where it has none (a write that filled the disk
    names no file), so that its one line says where; ``exc`` itself otherwise."""
    if exc.filename is not None or exc.errno is None:
        return exc
    return OSError(exc.errno, exc.strerror or str(exc), str(path))


def pack_os_error(exc: OSError) -> dict:
    """An OS error as a plain value a sandbox child can send back (its exceptions arrive as
    text only), so that the parent raises it again with its errno (:func:`raise_packed`)."""
    return {"os_error": [exc.errno, exc.strerror or str(exc), exc.filename]}


def raise_packed(value) -> None:
    """Raise the OS error :func:`pack_os_error` packed into ``value``, if it is one."""
    if isinstance(value, dict) and "os_error" in value:
        errno_, strerror, filename = value["os_error"]
        raise OSError(errno_, strerror, filename)


def describe_os_error(exc: OSError, again: str = "run the same command again") -> str:
    """``PATH: problem; what to do`` for an OS error; ``again``: how the command resumes."""
    where = exc.filename if exc.filename is not None else None
    what = _OS_ADVICE.get(exc.errno, exc.strerror or str(exc))
    what = what.replace("{again}", again)
    if where is None:
        return f"{what} ({exc})" if exc.errno in _OS_ADVICE else str(exc)
    return f"{where}: {what}"


def describe_error(exc: BaseException, again: str = "run the same command again") -> str:
    """The one line a command ends with for ``exc`` (no newline in it); ``again``: how the
    command resumes after a full disk."""
    if isinstance(exc, OSError) and exc.errno is not None:
        text = describe_os_error(exc, again)
    elif isinstance(exc, (DatasetError, ValueError, FileNotFoundError, KeyError, OSError)):
        text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    else:
        text = (
            f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback "
            "and report it)"
        )
    return " ".join(text.split())
