"""One line for every failure a command ends with: the path, the problem, what to do.

The CLI ends every command through :func:`describe_error`: OS errors (a read-only or full
disk, a permission, a missing file), damaged datasets and checkpoints, and bad configuration
become one line naming the path; anything else is named as an internal error, with the
traceback behind ``--debug`` (or ``BPTDATA_DEBUG=1``).
"""

from __future__ import annotations

import errno

#: what to do after each kind of OS error, by errno
_OS_ADVICE = {
    errno.EROFS: "read-only file system; give an --out on a writable disk",
    errno.EACCES: "permission denied; give an --out you may write, or change its permissions",
    errno.EPERM: "operation not permitted; give an --out you may write",
    errno.ENOSPC: "no space left on device; free some space and run the same command again "
    "(it resumes from what is done)",
    errno.EDQUOT: "disk quota exceeded; free some space and run the same command again "
    "(it resumes from what is done)",
    errno.ENOENT: "no such file or folder",
    errno.ENOTDIR: "a path component is not a folder",
    errno.EISDIR: "is a folder, not a file",
}


def describe_os_error(exc: OSError) -> str:
    """``PATH: problem; what to do`` for an OS error."""
    where = exc.filename if exc.filename is not None else None
    what = _OS_ADVICE.get(exc.errno, exc.strerror or str(exc))
    if where is None:
        return f"{what} ({exc})" if exc.errno in _OS_ADVICE else str(exc)
    return f"{where}: {what}"


def describe_error(exc: BaseException) -> str:
    """The one line a command ends with for ``exc`` (no newline in it)."""
    from .dataset import DatasetError

    if isinstance(exc, OSError) and exc.errno is not None:
        text = describe_os_error(exc)
    elif isinstance(exc, (DatasetError, ValueError, FileNotFoundError, KeyError, OSError)):
        text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    else:
        text = (
            f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback "
            "and report it)"
        )
    return " ".join(text.split())
