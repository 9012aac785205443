"""Discovery: every entry under the input roots, sorted, each a file to load or rejected with a
reason before it is opened (nothing under a root is skipped)."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
from typing import NamedTuple

from ..io.open import inside
from .config import DiscoverConfig


class Entry(NamedTuple):
    """One discovered entry: a unit item of ingest.

    ``root`` is the index of its input root, ``source`` its path relative to it (POSIX);
    ``reason`` is ``""`` for a file to load, else why it is rejected unopened, with ``detail``.
    """

    root: int
    source: str
    reason: str = ""
    detail: str = ""


def _has_extension(name: str, extensions: tuple[str, ...]) -> bool:
    low = name.lower()
    return any(low.endswith("." + e) for e in extensions)


def discover(
    roots: list[str], cfg: DiscoverConfig, max_file_bytes: int, exclude: tuple[str, ...] = ()
) -> tuple[list[Entry], str]:
    """Every entry under ``roots``, sorted, as unit items, and a fingerprint of what was seen.

    An item is an :class:`Entry`: ``reason`` is ``""`` for a file to load, else why it is
    rejected without being opened (``unsupported_format``,
    ``not_a_file``, ``symlink_loop``, ``broken_symlink``, ``unsafe_reference``, ``empty_file``,
    ``too_large_file``, ``bad_filename``). Symlinked folders are not followed. Nothing under a
    root is skipped except the folders in ``exclude`` (real paths: the output folder).
    """
    items: list[Entry] = []
    seen = hashlib.sha256()

    def add(ri, rel, reason="", detail="", st=None):
        items.append(Entry(ri, rel, reason, detail))
        seen.update(json.dumps([ri, rel, reason, st and (st.st_size, st.st_mtime_ns)]).encode())

    def visit_file(ri, root_real, path, rel, is_link):
        if is_link:
            try:
                real = os.path.realpath(path, strict=True)
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    return add(ri, rel, "symlink_loop", "symlink resolves to itself")
                return add(ri, rel, "broken_symlink", f"symlink target missing ({exc.strerror})")
            except RuntimeError:
                return add(ri, rel, "symlink_loop", "symlink resolves to itself")
            if not inside(real, root_real):
                return add(ri, rel, "unsafe_reference", "symlink points outside the input root")
            if os.path.isdir(real):
                return add(ri, rel, "not_a_file", "symlink to a folder (not followed)")
        try:
            st = os.stat(path)
        except OSError as exc:
            return add(ri, rel, "load_error", f"cannot stat: {exc.strerror}")
        if not stat.S_ISREG(st.st_mode):
            return add(ri, rel, "not_a_file", "not a regular file (device, FIFO or socket)")
        if not _has_extension(rel, cfg.extensions):
            ext = os.path.splitext(rel)[1] or "(none)"
            return add(ri, rel, "unsupported_format", f"extension {ext} is not a mesh format", st)
        if st.st_size == 0:
            return add(ri, rel, "empty_file", "zero bytes", st)
        if st.st_size > max_file_bytes:
            return add(ri, rel, "too_large_file", f"{st.st_size} bytes > {max_file_bytes}", st)
        add(ri, rel, "", "", st)

    def walk(ri, root_real, folder, prefix):
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as exc:
            return add(ri, prefix.rstrip("/") or ".", "load_error", f"cannot list: {exc.strerror}")
        for e in entries:
            rel = prefix + e.name
            try:
                rel.encode("utf-8")
            except UnicodeEncodeError:  # Parquet strings are UTF-8: say so, never crash
                safe = rel.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
                add(ri, safe, "bad_filename", "the name is not valid UTF-8 (not read)")
                continue
            if e.is_symlink():
                visit_file(ri, root_real, e.path, rel, True)
            elif e.is_dir(follow_symlinks=False):
                if os.path.realpath(e.path) in exclude:
                    continue  # the dataset being written, inside an input folder
                if _has_extension(e.name, cfg.extensions):
                    add(ri, rel, "not_a_file", "a folder named like a mesh file")
                walk(ri, root_real, e.path, rel + "/")
            else:
                visit_file(ri, root_real, e.path, rel, False)

    for ri, root in enumerate(roots):
        if os.path.isdir(root):
            walk(ri, os.path.realpath(root), root, "")
        else:  # a single file given as SRC: its folder is the root
            folder = os.path.realpath(os.path.dirname(root))
            visit_file(ri, folder, root, os.path.basename(root), os.path.islink(root))
    return items, seen.hexdigest()
