"""Archives as folders: each mesh file inside a zip or tar is an input of its own.

Discovery lists an archive's mesh members (:func:`list_members`) and gives each a row whose
source is ``pack.zip/Chair.glb``; :func:`load_member` loads one, its companion files (.mtl,
.bin, textures) resolved inside the archive only (:class:`ArchiveResolver`). The archive is
unpacked once per process for all its members (:func:`archive_files`, under the same byte
budget as before). A split zip (``pack.zip`` with ``pack.z01``...) is named as such, with the
parts missing and how to join them.
"""

from __future__ import annotations

import os
import posixpath
import struct
import tempfile
import threading

import trimesh

from .archives import _MEMBER_MESHES, archive_files
from .load import NATIVE, RawMesh, load_mesh_safe
from .resolvers import ArchiveResolver
from .scene import ARCHIVES, LoadError, file_type

#: the extensions of the mesh files an archive member may be: trimesh's, its optional
#: packages' and bptdata's own loaders'
MEMBER_MESHES = _MEMBER_MESHES | NATIVE
#: formats whose reader needs a path (their bytes go to a private temporary file)
_BY_PATH = frozenset({"usd", "usda", "usdc", "usdz", "blend"})
_cache = threading.local()  # the archive last unpacked by this thread: (key, files)


def _kind(name: str) -> str:
    return trimesh.util.split_extension(name, special=["tar.gz", "tar.bz2"]).lower()


def is_archive(path: str) -> bool:
    """Whether ``path`` is named like an archive bptdata reads as a folder."""
    return file_type(path) in ARCHIVES


def split_zip(path: str | os.PathLike) -> str | None:
    """Why the zip ``path`` cannot be read alone, when it is the last part of a split zip.

    A split zip's end record names the part it is on (``zip -s`` writes ``.z01``, ``.z02``...,
    then the ``.zip``); the detail lists the parts missing beside it and how to join them.
    None for a whole zip.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - (1 << 16) - 22))
            tail = fh.read()
    except OSError:
        return None
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or at + 8 > len(tail):
        return None
    disk = struct.unpack_from("<H", tail, at + 4)[0]
    stem = path[: -len(".zip")] if path.lower().endswith(".zip") else path
    parts = [f"{stem}.z{i:02d}" for i in range(1, disk + 1)]
    if disk == 0:
        return None
    missing = [os.path.basename(p) for p in parts if not os.path.isfile(p)]
    name = os.path.basename(path)
    whole = os.path.basename(stem) + "-joined.zip"
    detail = f"{name} is the last of {disk + 1} parts of a split zip"
    if missing:
        detail += f"; missing beside it: {', '.join(missing)}"
    return detail + f"; join the parts with `zip -s 0 {name} --out {whole}` and ingest that"


def list_members(path: str | os.PathLike, max_bytes: int | None = None) -> list[str]:
    """The mesh files of the archive ``path``, sorted, by their names in it.

    Raises
    ------
    LoadError
        ``split_archive`` (the detail says which parts are missing and how to join them),
        ``no_faces`` (no mesh member), ``too_large_file``, ``load_error`` (as
        :func:`~bptdata.io.archives.archive_files`; a member that is itself an archive).
    """
    path = os.fspath(path)
    if file_type(path) == "zip":
        why = split_zip(path)
        if why:
            raise LoadError(path, "split_archive", why)
    try:  # unpacked under the budget and let go: discovery holds no archive's bytes
        files = archive_files(path, None, max_bytes)
    except LoadError:
        raise
    except Exception as exc:  # zipfile, tarfile, gzip and bz2 raise many types
        raise LoadError(path, "load_error", f"{type(exc).__name__}: {exc}") from exc
    names = sorted(n for n in files if _kind(n) in MEMBER_MESHES)
    for n in files:
        if _kind(n) in ARCHIVES:
            raise LoadError(path, "load_error", f"archive member {n} is an archive (not read)", n)
    if not names:
        raise LoadError(path, "no_faces", f"no mesh file among the {len(files)} archive members")
    return names


def _files(path: str, max_bytes: int | None) -> dict[str, bytes]:
    """:func:`archive_files` of ``path``, kept for the next call on the same archive (one
    thread reads an archive's members one after another)."""
    st = os.stat(path)
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns, max_bytes)
    hit = getattr(_cache, "entry", None)
    if hit is not None and hit[0] == key:
        return hit[1]
    _cache.entry = None  # the last one is let go before the next is read
    files = archive_files(path, None, max_bytes)
    _cache.entry = (key, files)
    return files


def split_member(path: str) -> tuple[str, str] | None:
    """``(archive, member)`` when ``path`` names a file inside an archive on disk
    (``in/pack.zip/chairs/Chair.glb``), else None."""
    parts = path.split(os.sep)
    for k in range(1, len(parts)):
        head = os.sep.join(parts[:k])
        if head and is_archive(head) and os.path.isfile(head):
            return head, "/".join(parts[k:])
    return None


def member_bytes(archive: str, member: str, max_bytes: int | None = None) -> bytes:
    """The bytes of ``member`` of ``archive`` (``load_error`` when it holds no such file)."""
    try:
        files = _files(archive, max_bytes)
    except LoadError:
        raise
    except Exception as exc:
        raise LoadError(archive, "load_error", f"{type(exc).__name__}: {exc}") from exc
    if member not in files:
        raise LoadError(archive, "load_error", f"no member {member} in the archive", member)
    return files[member]


def load_member(
    archive: str,
    member: str,
    max_faces: int | None = None,
    times: dict | None = None,
    data: bytes | None = None,
    max_bytes: int | None = None,
) -> tuple[RawMesh, list]:
    """:func:`~bptdata.io.load.load_mesh_safe` of one archive member, references inside the
    archive (relative to the member's folder); errors name ``archive/member``.

    ``data``: the member's bytes when read already (:func:`member_bytes`).
    """
    data = member_bytes(archive, member, max_bytes) if data is None else data
    shown = f"{archive}/{member}"
    files = _files(archive, max_bytes)
    resolver = ArchiveResolver(files, posixpath.dirname(member))
    if _kind(member) not in _BY_PATH:
        return load_mesh_safe(shown, max_faces, True, times, data, max_bytes, resolver)
    with tempfile.TemporaryDirectory(prefix="bptdata-member-") as tmp:
        # USD and Blender read a path: the member alone in a private folder (its own
        # references to other members are not found there: nothing outside is opened)
        local = os.path.join(tmp, posixpath.basename(member))
        with open(local, "wb") as fh:
            fh.write(data)
        try:
            return load_mesh_safe(local, max_faces, True, times, data, max_bytes)
        except LoadError as exc:
            raise LoadError(shown, exc.reason, exc.detail.replace(local, shown)) from exc
