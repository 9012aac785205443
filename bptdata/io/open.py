"""The one hardened way bptdata opens a file it did not write: inside a root, checked as opened.

A path is resolved and checked to lie inside its root before it is opened, opened without
following a symlink and without blocking (a FIFO swapped in would block the read), and what was
opened is checked again (Linux's ``/proc/self/fd``: a folder swapped meanwhile); then it must be
a regular file, read to one byte past the size limit (a file that grew is refused, not read
whole).
"""

from __future__ import annotations

import os
import stat


class Refused(Exception):
    """A file bptdata does not read; ``reason`` is the reject code (``not_a_file``,
    ``unsafe_reference``, ``too_large_file``), ``detail`` says why."""

    def __init__(self, reason: str, detail: str):
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}")


def inside(path: str, root: str) -> bool:
    """Whether the real path ``path`` is ``root`` or lies under it (both resolved)."""
    return os.path.commonpath([path, root]) == root


def read_inside(real: str, root: str | None, max_bytes: int | None = None) -> bytes:
    """The bytes of the regular file at the resolved path ``real``, which must stay in ``root``.

    ``root`` (resolved; None: no containment check, symlinks followed) is checked again on
    the open file. ``max_bytes``: more is ``too_large_file``.

    Raises
    ------
    Refused
        ``not_a_file``, ``unsafe_reference`` (what was opened lies outside ``root``),
        ``too_large_file``.
    OSError
        The file cannot be opened or read.
    """
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    if root is not None:
        flags |= getattr(os, "O_NOFOLLOW", 0)  # no symlink swapped in meanwhile
    fd = os.open(real, flags)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise Refused("not_a_file", "not a regular file")
        if root is not None:  # and what was opened is still inside (a folder swapped)
            try:
                opened = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:  # not Linux
                opened = os.path.realpath(real)
            if not inside(opened, root):
                raise Refused("unsafe_reference", "outside its root")
        limit = max_bytes + 1 if max_bytes is not None else None
        parts, size = [], 0
        while limit is None or size < limit:
            part = os.read(fd, 1 << 24 if limit is None else min(1 << 24, limit - size))
            if not part:
                break
            parts.append(part)
            size += len(part)
    finally:
        os.close(fd)
    if max_bytes is not None and size > max_bytes:
        raise Refused("too_large_file", f"more than {max_bytes} bytes")
    return parts[0] if len(parts) == 1 else b"".join(parts)
