"""Archives (zip, tar.gz, tar.bz2, bz2) read in one pass under a byte budget, every mesh member
loaded or the archive refused naming the member."""

from __future__ import annotations

import io
import os
import posixpath
import stat

import trimesh

from .precheck import _check_truncated, precheck_faces
from .resolvers import ArchiveResolver, member_name
from .scene import ARCHIVES, LoadError, file_type

#: extensions of the mesh files an archive may hold (read, or failing with a reason, never
#: skipped): trimesh's mesh formats and those it reads with optional packages
_MEMBER_MESHES = frozenset(trimesh.exchange.load.mesh_formats()) | {
    "3dxml",
    "3mf",
    "ctm",
    "dae",
    "xaml",
    "zae",
}


class _TarStream(io.RawIOBase):
    """A tar's decompressed stream, read once from start to end.

    ``cap``: it refuses to go past that many bytes, before it reads them (tarfile reads header
    records, long names and pax, whole, so the cap is on the stream); None for no cap. The
    latest reads since the last seek, at least :attr:`KEEP` bytes of them, are kept
    (:meth:`block_at`): a gzip or bzip2 stream seeks back only by decompressing again from its
    start.
    """

    KEEP = 1 << 16

    def __init__(self, raw, cap: int | None, path: str):
        from collections import deque

        self.raw, self.cap, self.path = raw, cap, path
        self.pos = raw.tell()
        self.kept: deque = deque()  # (position, bytes) of the latest reads, in order
        self.kept_bytes = 0

    def _over(self) -> LoadError:
        detail = f"the archive unpacks to a tar stream of more than {self.cap} bytes"
        return LoadError(self.path, "too_large_file", detail)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.pos

    def seek(self, offset: int, whence: int = 0) -> int:
        target = offset if whence == 0 else self.pos + offset if whence == 1 else None
        if target is None:
            raise io.UnsupportedOperation("seek from the end")
        if self.cap is not None and target > self.cap:
            raise self._over()
        if target != self.pos:
            self.kept.clear()  # what is kept is the bytes just before the position
            self.kept_bytes = 0
        self.pos = self.raw.seek(target)
        return self.pos

    def read(self, n: int = -1) -> bytes:
        pos = self.pos
        if self.cap is None:
            data = self.raw.read(n)
        else:
            room = self.cap - pos + 1  # one byte past the cap tells a longer stream
            data = self.raw.read(room if n is None or n < 0 else min(n, room))
            if pos + len(data) > self.cap:
                raise self._over()
        self.pos = pos + len(data)
        if data:
            self.kept.append((pos, data))
            self.kept_bytes += len(data)
            while self.kept_bytes - len(self.kept[0][1]) >= self.KEEP:
                self.kept_bytes -= len(self.kept.popleft()[1])
        return data

    def readinto(self, b) -> int:
        data = self.read(len(b))
        b[: len(data)] = data
        return len(data)

    def block_at(self, offset: int, n: int) -> bytes:
        """The ``n`` bytes at ``offset`` (or fewer at the end): those kept, then read on from
        the current position; decompressed again from the start when they are not kept."""
        end = self.pos
        start = self.kept[0][0] if self.kept else end
        if not start <= offset <= end:
            self.seek(offset)
            return self.read(n)
        have = b"".join(d for _, d in self.kept)[offset - start :][:n]
        return have + (self.read(n - len(have)) if len(have) < n else b"")


#: bytes a tar stream may hold beyond twice the budget, for headers and padding (1 MiB: about
#: a thousand members' worth on top of the doubling)
TAR_STREAM_SLACK = 1 << 20
#: pax header keys a tar member may carry (real ones carry a handful: path, times, xattrs)
MAX_PAX_KEYS = 256


def archive_files(
    path: str | os.PathLike, kind: str | None = None, max_bytes: int | None = None
) -> dict[str, bytes]:
    """The regular files of an archive (zip, tar.gz, tar.bz2, bz2) by their names in it.

    Names as :func:`member_name` gives them. Unlike ``trimesh.util.decompress`` nothing is
    dropped silently: two members of one name are a :class:`LoadError` (``load_error``); a
    link (a tar hard or symbolic link, a zip symbolic link) is read as the member it points to
    in the archive, and one that points to nothing there (or round in a cycle), or a device or
    FIFO entry, is an error when named like a mesh file (else left out, like a missing
    texture); an absolute link target points out of the archive, to nothing in it. macOS
    resource forks (``__MACOSX/``, ``._*``) are left out. A ``.bz2`` holds one file, named as
    the archive without ``.bz2`` (not its folder). A tar is read in one pass over its
    decompressed stream, each member's data right after its header, and its links take their
    targets' bytes from the members read (seeking back in a gzip or bzip2 stream decompresses
    it again from the start).
    ``max_bytes``: more bytes than this unpacked is ``too_large_file``: the sizes a zip's
    directory declares are counted before anything is read, and then what each member really
    gives (read in bounded pieces); a tar's members' declared sizes are counted as their
    headers are read, one at a time, and its decompressed stream, header records included
    (tarfile reads long-name and pax records whole), is cut at twice the budget plus
    :data:`TAR_STREAM_SLACK`; the members' pax header keys (about 100 bytes each: a global
    header's keys are copied into every later member) may hold as much again, and a member
    with more than :data:`MAX_PAX_KEYS` is refused; a negative declared size is a ``load_error``; links count
    again as their targets' bytes. With it, zip members compressed
    otherwise than stored or deflated (bzip2, lzma: Python's zipfile unpacks a whole piece of
    those at once, however large) are not read (``load_error``).
    """
    import bz2
    import tarfile
    import zipfile

    path = os.fspath(path)
    kind = kind or file_type(path)
    files: dict[str, bytes] = {}
    unpacked = 0

    def budget(size: int) -> None:  # bytes to unpack, counted before they are where declared
        nonlocal unpacked
        unpacked += size
        if max_bytes is not None and unpacked > max_bytes:
            detail = f"the archive unpacks to at least {unpacked} bytes > {max_bytes}"
            raise LoadError(path, "too_large_file", detail)

    def add(name: str, read) -> None:
        name = member_name(name)
        base = posixpath.basename(name)
        if name.startswith("__MACOSX/") or base.startswith("._"):
            return
        if name in files:
            detail = f"the archive holds two members named {name}"
            raise LoadError(path, "load_error", detail, name)
        files[name] = read()

    def unreadable(name: str, link: bool) -> None:
        if mesh_like(name):
            what = "a link to nothing in the archive" if link else "not a file"
            raise LoadError(path, "load_error", f"archive member {name} is {what}", name)

    def mesh_like(name: str) -> bool:
        ext = trimesh.util.split_extension(name, special=["tar.gz", "tar.bz2"]).lower()
        return ext in _MEMBER_MESHES or ext in ARCHIVES

    def read_member(z, info) -> bytes:  # what it really holds, counted as it comes
        bounded = info.compress_type in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)
        if max_bytes is None and not bounded:
            return z.read(info)
        if not bounded:
            method = {zipfile.ZIP_BZIP2: "bzip2", zipfile.ZIP_LZMA: "lzma"}.get(
                info.compress_type, f"method {info.compress_type}"
            )
            detail = f"archive member {info.filename}: {method} compression is not read"
            raise LoadError(path, "load_error", detail, info.filename)
        parts = []
        with z.open(info) as fh:
            while part := fh.read(1 << 20):
                budget(len(part))
                parts.append(part)
        return b"".join(parts)

    if kind == "zip":
        links = {}  # symbolic links (``zip --symlinks``): their data is the target's name
        with zipfile.ZipFile(path) as z:
            declared = sum(info.file_size for info in z.infolist())
            budget(declared)  # a bomb: refused unread
            unpacked -= declared  # then what the members really give
            for info in z.infolist():
                if stat.S_ISLNK(info.external_attr >> 16):
                    name = member_name(info.filename)
                    if name in links:
                        detail = f"the archive holds two members named {name}"
                        raise LoadError(path, "load_error", detail, name)
                    links[name] = read_member(z, info).decode("utf-8", "replace")
                elif not info.is_dir():
                    add(info.filename, lambda info=info: read_member(z, info))
        for name, target in links.items():
            at = name  # the link being followed: a target is relative to its folder
            for _ in range(40):  # a chain of links, as far as the kernel follows one
                if target.startswith("/"):  # out of the archive, to the disk
                    target = None
                    break
                target = member_name(posixpath.join(posixpath.dirname(at), target))
                if target not in links:
                    break
                at, target = target, links[target]
            else:  # still a link after 40: a cycle
                target = None
            if target in files:
                budget(len(files[target]))  # each link is one more file to parse
                add(name, lambda target=target: files[target])
            else:
                unreadable(name, True)
    elif kind in ("tar.gz", "tar.bz2"):
        import gzip

        raw = (gzip.GzipFile if kind == "tar.gz" else bz2.BZ2File)(path)
        # the files' bytes are counted exactly (budget); the stream also holds a 512-byte
        # header and padding per member: room for those
        cap = None if max_bytes is None else 2 * max_bytes + TAR_STREAM_SLACK
        stream = _TarStream(raw, cap, path)
        with stream, tarfile.open(fileobj=stream, mode="r:") as t:
            entries, keys = [], 0  # (member, its name, its data or None), in order
            for m in t:  # one pass: each member's data is read right after its header
                if len(m.pax_headers) > MAX_PAX_KEYS:  # tarfile copies a global header's
                    # keys into every later member: K keys x N members
                    detail = f"archive member {m.name}: {len(m.pax_headers)} pax header keys"
                    raise LoadError(path, "too_large_file", detail, m.name)
                if m.size < 0:  # a pax "size" may say anything; a negative one would
                    # credit the budget (and ends tarfile's reading early)
                    detail = f"archive member {m.name} declares {m.size} bytes"
                    raise LoadError(path, "load_error", detail, m.name)
                # the keys' copies held for this member (a dict entry is ~100 bytes), counted
                # apart from the files' bytes, against the same limit
                keys += sum(100 + len(k) + len(str(v)) for k, v in m.pax_headers.items())
                if max_bytes is not None and keys > max_bytes:
                    detail = f"the archive's pax headers hold about {keys} bytes > {max_bytes}"
                    raise LoadError(path, "too_large_file", detail)
                if m.isdir():
                    continue
                data = None
                if m.isfile():
                    budget(m.size)  # a bomb is refused at its first header, unread
                    try:
                        data = t.extractfile(m).read()
                    except tarfile.TarError:
                        data = None
                    if stream.tell() > t.offset:  # a sparse map that reads more than the
                        # member stores: tarfile would seek back to the next header, and the
                        # stream would be decompressed again from its start, per member
                        detail = f"archive member {m.name} reads past its stored data"
                        raise LoadError(path, "load_error", detail, m.name)
                entries.append((m, member_name(m.name), data))
            # tarfile ends quietly at a header it cannot read after the first (a pax "size"
            # such as "0x10"): what follows it is data, where the end holds only zero blocks
            if stream.block_at(t.offset, 2 * tarfile.BLOCKSIZE).strip(b"\0"):
                detail = f"unreadable tar header at byte {t.offset} (the members after it)"
                raise LoadError(path, "load_error", detail)
        # links are read as their targets in the archive, never from the disk, and never by
        # seeking back in the stream (each would decompress it again from its start)
        where: dict[str, list[int]] = {}  # a name -> the members of that name, in order
        for k, (_, name, _) in enumerate(entries):
            where.setdefault(name, []).append(k)
        for k, (m, name, data) in enumerate(entries):
            if m.islnk() or m.issym():
                data = _tar_link_target(entries, where, k)
                if data is not None:  # a link's header declares no size: its target's
                    budget(len(data))
            if data is not None:
                add(name, lambda data=data: data)
            else:
                unreadable(name, m.issym() or m.islnk())
    elif kind == "bz2":
        with bz2.open(path) as fh:
            limit = -1 if max_bytes is None else max_bytes + 1
            data = fh.read(limit)
            budget(len(data))
            files[os.path.basename(path)[: -len(".bz2")]] = data
    else:
        raise LoadError(path, "load_error", f"not an archive format: {kind}")
    return files


def _tar_link_target(entries: list, where: dict[str, list[int]], k: int) -> bytes | None:
    """The data of the member the link ``entries[k]`` points to, as tarfile would find it: a
    hard link's target by its name in the archive, the last member of that name before it; a
    symbolic link's relative to its folder, the last of that name in the archive (an absolute
    one points out of it). None for nothing there, not a file, or a chain of more than 40
    links (a cycle)."""
    for _ in range(40):
        m, name, _ = entries[k]
        if m.issym():
            if m.linkname.startswith("/"):
                return None
            folder = posixpath.dirname(name)
            found = where.get(member_name(posixpath.join(folder, m.linkname)), [])
        else:
            found = [j for j in where.get(member_name(m.linkname), []) if j < k]
        if not found:
            return None
        j = found[-1]
        target, _, data = entries[j]
        if not (target.islnk() or target.issym()):
            return data  # None for a device, a FIFO or an unreadable file
        k = j
    return None


def load_archive(
    path: str | os.PathLike,
    kind: str | None = None,
    max_faces: int | None = None,
    refused: list | None = None,
    max_bytes: int | None = None,
) -> trimesh.Scene:
    """Every mesh file in an archive (zip, tar.gz, tar.bz2, bz2) as one scene, or an error.

    What ``trimesh.load_scene`` does with an archive (each mesh member loaded, the scenes
    appended), except that nothing is dropped silently: trimesh skips a member that fails to
    load, or that it cannot read (a format of an optional package, a link, a repeated name)
    and keeps the rest; here each is a :class:`LoadError` naming the member (``load_error``),
    as is a member that is itself an archive (not read). Each member gets the header checks of
    :func:`precheck` (``max_faces`` over the archive) and an :class:`ArchiveResolver` for its
    references (``refused`` collects those refused). No mesh member at all is ``no_faces``.
    ``max_bytes``: the most the archive may unpack to (:func:`archive_files`).
    """
    path = os.fspath(path)
    files = archive_files(path, kind, max_bytes)
    scenes, total = [], 0
    for name, data in files.items():
        ext = trimesh.util.split_extension(name, special=["tar.gz", "tar.bz2"]).lower()
        if ext in ARCHIVES:
            detail = f"archive member {name} is an archive (not read)"
            raise LoadError(path, "load_error", detail, name)
        if ext not in _MEMBER_MESHES:
            continue  # textures, materials, buffers: there for the references
        try:
            _check_truncated(name, data)
        except LoadError as exc:
            detail = f"archive member {name}: {exc.detail}"
            raise LoadError(path, exc.reason, detail, name) from None
        declared = precheck_faces(name, data)
        total += declared or 0
        if max_faces is not None and total > max_faces:
            raise LoadError(path, "too_many_faces", f"{total} faces > {max_faces} in the archive")
        own: list[str] = []  # this member's refused references
        resolver = ArchiveResolver(files, posixpath.dirname(name), own)
        try:
            scene = trimesh.load_scene(
                io.BytesIO(data), file_type=ext, resolver=resolver, process=False
            )
        except Exception as exc:  # trimesh raises many types on bad input
            reason = "unsafe_reference" if own else "load_error"
            why = "refused " + "; ".join(map(repr, own)) if own else f"{type(exc).__name__}: {exc}"
            raise LoadError(path, reason, f"archive member {name}: {why}", name) from exc
        finally:
            if refused is not None:
                refused.extend(own)
        scenes.append(scene)
    if not scenes:
        raise LoadError(path, "no_faces", f"no mesh file among the {len(files)} archive members")
    return trimesh.scene.scene.append_scenes(scenes)
