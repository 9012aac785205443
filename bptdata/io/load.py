"""Load a mesh file with trimesh into plain (vertices, faces) arrays.

Scenes are flattened with their node transforms, as ``trimesh.load(path, force='mesh',
process=False)`` does in the reference: every instance gets its own transformed copy of the
geometry's vertices, and a transform that mirrors flips the winding of its faces.
"""

from __future__ import annotations

import io
import json
import os
import posixpath
import stat
import threading
import time
import urllib.parse
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh import transformations

try:
    from .. import _mesh  # the C fast path of the glTF header's face count
except ImportError:  # built without a C compiler: json.loads does it
    _mesh = None

# trimesh up to 5.2.4 names the frames of a glTF mesh's extra primitives with a random
# 6-hex-digit id (``util.unique_id``, 24 bits of ``random``) and never checks it: when two ids
# of one file repeat, one primitive's frame replaces the other's and its geometry is lost (seen
# once in a test run, on a 14-primitive corpus file). While bptdata loads a file, ids are drawn
# again until new; the patch is in place only during bptdata's own loads.
_LOADING = threading.local()
_trimesh_unique_id = trimesh.util.unique_id
_PATCH_LOCK = threading.Lock()
_patch_users = 0


def _unique_id(length: int = 12) -> str:
    """``trimesh.util.unique_id``, never repeating within one :func:`load_mesh` call."""
    uid = _trimesh_unique_id(length)
    seen = getattr(_LOADING, "ids", None)
    if seen is not None:
        while uid in seen:
            uid = _trimesh_unique_id(length)
        seen.add(uid)
    return uid


@contextmanager
def _fresh_ids() -> Iterator[None]:
    """Within the block, this thread's trimesh ids never repeat; trimesh's own function is
    restored when the last thread inside leaves (other threads see ids as trimesh draws them)."""
    global _patch_users
    with _PATCH_LOCK:
        if _patch_users == 0:
            trimesh.util.unique_id = _unique_id
        _patch_users += 1
    _LOADING.ids = set()
    try:
        yield
    finally:
        _LOADING.ids = None
        with _PATCH_LOCK:
            _patch_users -= 1
            if _patch_users == 0:
                trimesh.util.unique_id = _trimesh_unique_id


_IDENTITY4 = np.eye(4)
#: formats trimesh unpacks (zip, bz2, tar.gz, tar.bz2): read from the path, not from bytes
_ARCHIVES = frozenset(trimesh.exchange.load.compressed_loaders)
_IDENTITY3 = np.eye(3)


class LoadError(Exception):
    """A file could not be read as a triangle mesh; ``reason`` is a short code.

    ``member``: the archive member the error is about (its detail names it), if any.
    """

    def __init__(self, path: str | os.PathLike, reason: str, detail: str, member=None):
        self.path = os.fspath(path)
        self.reason = reason
        self.detail = detail
        self.member = member
        super().__init__(f"{self.path}: {reason}: {detail}")


@dataclass(frozen=True)
class RawMesh:
    """A mesh as loaded: float vertices (V, 3) and int64 triangle faces (F, 3)."""

    vertices: np.ndarray
    faces: np.ndarray


def scene_to_arrays(scene: trimesh.Scene, max_faces: int | None = None) -> RawMesh:
    """Concatenate every triangle-mesh instance of ``scene`` with its world transform.

    Matches ``Scene.to_mesh()`` of trimesh 5.2 vertex for vertex, without copying
    visuals or building intermediate Trimesh objects. ``max_faces``: the instances are counted
    first, and more faces than this raise ``too_many_faces`` (:class:`LoadError`, path empty)
    before any copy is made (a small file can place one mesh many times).
    """
    instances = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geom = scene.geometry.get(name)
        if isinstance(geom, trimesh.Trimesh):
            instances.append((transform, geom))
    if max_faces is not None:
        total = sum(len(geom.faces) for _, geom in instances)
        if total > max_faces:
            raise LoadError("", "too_many_faces", f"the scene places {total} faces > {max_faces}")
    verts, faces = [], []
    offset = 0
    for transform, geom in instances:
        v = np.asarray(geom.vertices, dtype=np.float64)
        f = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
        matrix = np.asarray(transform, dtype=np.float64)
        if not trimesh.util.allclose(matrix, _IDENTITY4, 1e-8):
            v = transformations.transform_points(v, matrix=matrix)
            rotates = not trimesh.util.allclose(matrix[:3, :3], _IDENTITY3, atol=1e-6)
            if rotates and transformations.flips_winding(matrix):
                f = f[:, ::-1]
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    if not verts:
        return RawMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    return RawMesh(np.concatenate(verts), np.concatenate(faces))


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


class ArchiveResolver(trimesh.resolvers.Resolver):
    """The files of an archive (name -> bytes), for the member being loaded.

    A reference is looked up relative to that member's folder in the archive (trimesh's own
    ``ZipResolver`` looks from the top first, so ``big/model.gltf`` could read another model's
    buffer of the same name); absolute names, URLs and names that climb out of the archive are
    refused (:class:`UnsafeReference`, listed in ``refused``). Nothing outside is ever opened.
    """

    def __init__(self, files: dict, folder: str = "", refused: list | None = None):
        self.files = files
        self.folder = folder.strip("/")
        self.refused: list[str] = refused if refused is not None else []

    def namespaced(self, namespace: str) -> ArchiveResolver:
        return ArchiveResolver(self.files, self._path(namespace), self.refused)

    def _path(self, name) -> str:
        if isinstance(name, bytes):
            name = name.decode("utf-8", "replace")
        name = str(name).strip()
        absolute = name.startswith(("/", "\\", "~")) or name[1:2] == ":"
        if not name or absolute or "://" in name or name.startswith(("data:", "file:")):
            self.refused.append(name)
            raise UnsafeReference(f"refused to read {name!r}: not a name inside the archive")
        path = member_name(posixpath.join(self.folder, name))
        if path == ".." or path.startswith("../"):
            self.refused.append(name)
            raise UnsafeReference(f"refused to read {name!r}: outside the archive")
        return "" if path == "." else path

    def get(self, name: str) -> bytes:
        return _percent_decoded(self._get, name)

    def _get(self, name: str) -> bytes:
        path = self._path(name)
        if path not in self.files:
            raise FileNotFoundError(name)
        return self.files[path]

    def write(self, name: str, data) -> None:
        raise NotImplementedError("archives are read, not written")

    def keys(self):
        prefix = self.folder + "/" if self.folder else ""
        return [k[len(prefix) :] for k in self.files if k.startswith(prefix) and k != prefix]


def _percent_decoded(get, name):
    """``get(name)``, else ``get`` of ``name`` percent-decoded when that is another name.

    glTF URIs are RFC 3986 references: exporters write ``my%20buffer.bin`` for the file
    ``my buffer.bin``, and trimesh looks for the name as written (not found: the mesh failed to
    load). The name as written comes first (an OBJ's ``mtllib`` is a plain file name, and
    ``a%20b.mtl`` may be one); a decoded name gets the same checks (``%2e%2e/`` is ``../``).
    """
    try:
        return get(name)
    except FileNotFoundError:
        decoded = urllib.parse.unquote(name) if isinstance(name, str) else name
        if decoded == name or decoded != decoded.strip():  # (the resolvers strip a name)
            raise
        return get(decoded)


def member_name(name: str) -> str:
    """An archive member's name as bptdata keys it: POSIX separators (old Windows zippers
    write backslashes), ``./``, ``//`` and a leading ``/`` removed (``tar -C dir .`` stores
    ``./a.obj``); references are looked up the same way."""
    return posixpath.normpath(name.replace("\\", "/")).lstrip("/")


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
        return ext in _MEMBER_MESHES or ext in _ARCHIVES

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
        if ext in _ARCHIVES:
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


def file_type(path: str | os.PathLike) -> str:
    """The format trimesh reads ``path`` as: its extension, lower case (``tar.gz`` whole)."""
    return trimesh.util.split_extension(os.fspath(path), special=["tar.gz", "tar.bz2"]).lower()


def load_mesh(
    path: str | os.PathLike,
    resolver=None,
    times: dict | None = None,
    data: bytes | None = None,
    max_faces: int | None = None,
    max_bytes: int | None = None,
) -> RawMesh:
    """Load ``path`` as one triangle mesh (scene flattened, no processing).

    Parameters
    ----------
    path : path-like
        Any file trimesh reads (OBJ, GLB, glTF, PLY, STL, OFF, ...).
    resolver : trimesh resolver, optional
        Where referenced files (glTF buffers, OBJ materials) are looked up.
    times : dict, optional
        When given, the CPU seconds of trimesh's own parse are added under ``"parse"`` (the
        rest, flattening the scene, is bptdata's).
    data : bytes, optional
        The file's bytes, when the caller has read them already: trimesh parses them instead
        of reading the file again (its format still comes from the name; archives, whose
        members are typed by the archive's name, are read from the path).
    max_faces : int, optional
        More faces than this, counted over the scene's instances before they are copied,
        raise ``too_many_faces``.
    max_bytes : int, optional
        For an archive: more bytes than this unpacked is ``too_large_file``, found before they
        are read where the archive declares them (a zip bomb costs nothing).

    Raises
    ------
    LoadError
        ``load_error`` when trimesh fails; ``no_faces`` when nothing triangular is in it;
        ``too_many_faces``.
    """
    path = os.fspath(path)
    start = time.process_time()
    try:
        kind = file_type(path)
        with _fresh_ids():
            if kind in _ARCHIVES:  # members typed by their names, none dropped silently
                refused = getattr(resolver, "refused", None)
                scene = load_archive(path, kind, max_faces, refused, max_bytes)
            elif data is None:
                scene = trimesh.load_scene(path, resolver=resolver, process=False)
            else:
                source = io.BytesIO(data)
                scene = trimesh.load_scene(source, file_type=kind, resolver=resolver, process=False)
    except LoadError:
        raise
    except Exception as exc:  # trimesh raises many types on bad input
        raise LoadError(path, "load_error", f"{type(exc).__name__}: {exc}") from exc
    finally:
        if times is not None:
            times["parse"] = times.get("parse", 0.0) + time.process_time() - start
    try:
        raw = scene_to_arrays(scene, max_faces)
    except LoadError as exc:
        raise LoadError(path, exc.reason, exc.detail) from None
    except MemoryError:
        raise
    except Exception as exc:  # trimesh's scene graph on a broken node tree (a cycle, ...)
        raise LoadError(path, "load_error", f"{type(exc).__name__}: {exc}") from exc
    if len(raw.faces) == 0:
        raise LoadError(path, "no_faces", "the file holds no triangle faces")
    return raw


# ---------------------------------------------------------------------------- safe loading


class UnsafeReference(ValueError):
    """A file referenced from a mesh (glTF buffer, OBJ mtllib, texture) lies outside its folder."""


class SafeResolver(trimesh.resolvers.FilePathResolver):
    """A trimesh resolver that reads only files inside the loaded file's directory.

    Absolute names, URLs, names that climb out with ``..`` and symlinks that point outside are
    refused (:class:`UnsafeReference`) and listed in ``refused``; nothing is opened for them.
    Unlike trimesh's own resolver it never falls back to the bare file name.
    """

    def __init__(self, source: str | os.PathLike, refused: list | None = None, root=None):
        super().__init__(os.fspath(source))
        self.root = os.path.realpath(root if root is not None else self.parent)
        self.refused: list[str] = refused if refused is not None else []

    def namespaced(self, namespace: str) -> SafeResolver:
        return SafeResolver(os.path.join(self.parent, namespace), self.refused, self.root)

    def check(self, name: str) -> str:
        """The real path ``name`` refers to, or :class:`UnsafeReference` (recorded)."""
        name = str(name).strip()
        bad = None
        if not name:
            bad = "empty name"
        elif "://" in name or name.startswith(("data:", "file:")):
            bad = "a URL"
        elif (
            os.path.isabs(name)
            or name.startswith(("~", "\\"))
            or (len(name) > 1 and name[1] == ":")
        ):
            bad = "an absolute path"
        else:
            try:
                real = os.path.realpath(os.path.join(self.parent, name), strict=False)
            except (OSError, RuntimeError, ValueError) as exc:
                bad = f"unresolvable ({type(exc).__name__})"
            else:
                if os.path.commonpath([real, self.root]) != self.root:
                    bad = "outside the file's folder"
        if bad:
            self.refused.append(name)
            raise UnsafeReference(f"refused to read {name!r}: {bad}")
        return real

    def get(self, name: str):
        return _percent_decoded(self._get, name)

    def _get(self, name: str) -> bytes:
        real = self.check(name)
        # opened without blocking (a FIFO), then checked again as opened: it may have been
        # replaced (by a symlink out, say) since check() resolved it
        flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(real, flags | getattr(os, "O_NOFOLLOW", 0))
        except OSError:
            raise FileNotFoundError(name) from None
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise FileNotFoundError(f"{name} (not a regular file)")
            try:
                opened = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:  # not Linux
                opened = os.path.realpath(real)
            if os.path.commonpath([opened, self.root]) != self.root:
                self.refused.append(name)
                raise UnsafeReference(f"refused to read {name!r}: outside the file's folder")
            parts = []
            while part := os.read(fd, 1 << 24):
                parts.append(part)
            return b"".join(parts)
        finally:
            os.close(fd)

    def keys(self):  # listing the folder is not needed to load a mesh
        return iter(())


def _ply_faces(head: bytes) -> int | None:
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return None
    for line in head[:end].splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"face":
            return int(parts[2])
    return 0


def _off_faces(head: bytes) -> int | None:
    lines = [ln.split(b"#")[0].strip() for ln in head.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0].upper().endswith(b"OFF"):
        return None
    rest = lines[0][3:].split() if len(lines[0]) > 3 else []
    counts = rest or (lines[1].split() if len(lines) > 1 else [])
    return int(counts[1]) if len(counts) >= 2 else None


def _gltf_faces(doc: dict) -> int:
    """Triangles a glTF document instantiates (meshes times the nodes that place them)."""
    accessors = doc.get("accessors", [])
    per_mesh = []
    for mesh in doc.get("meshes", []):
        n = 0
        for prim in mesh.get("primitives", []):
            idx = prim.get("indices")
            acc = idx if idx is not None else prim.get("attributes", {}).get("POSITION")
            if isinstance(acc, int) and 0 <= acc < len(accessors):
                n += int(accessors[acc].get("count", 0)) // 3
        per_mesh.append(n)
    nodes = doc.get("nodes", [])
    total, visits = 0, 0
    stack = [n for s in doc.get("scenes", []) for n in s.get("nodes", [])]
    if not stack:
        stack = list(range(len(nodes)))
    while stack:
        i = stack.pop()
        visits += 1
        if visits > 1_000_000 or not isinstance(i, int) or not 0 <= i < len(nodes):
            return 1 << 62  # a node graph this big (or broken) is refused
        node = nodes[i]
        m = node.get("mesh")
        if isinstance(m, int) and 0 <= m < len(per_mesh):
            total += per_mesh[m]
        stack.extend(node.get("children", []))
    return total


def _gltf_doc(text: bytes) -> dict:
    """The parts of a glTF JSON header :func:`_gltf_faces` reads.

    In C where built (``bptdata._mesh.gltf_index``: it builds only those parts, a quarter of
    ``json.loads``'s cost on the artist corpus, and declines what the two could read
    differently), else, or when declined, the whole document with ``json.loads``.
    """
    if _mesh is not None:
        doc = _mesh.gltf_index(text)
        if doc is not None:
            return doc
    return json.loads(text)


def _open(path: str, data: bytes | None):
    """The file, or its bytes already read, as a binary file object."""
    return open(path, "rb") if data is None else io.BytesIO(data)


def precheck_faces(path: str | os.PathLike, data: bytes | None = None) -> int | None:
    """Triangles a file declares, read from its header without parsing the geometry.

    Covers binary STL, PLY, OFF, OBJ (``f`` lines; polygons count once), GLB and glTF. Returns
    None when the format is not covered or the header cannot be read (the loader decides).
    ``data``: the file's bytes when the caller has read them already (the file is not opened).
    A glTF node graph is walked path by path, so a cycle or a DAG of many paths counts as
    huge: refused before trimesh sees it (its loader would stop at an iteration limit, or
    spend a long time on it).
    """
    import struct

    path = os.fspath(path)
    name = path.lower()
    size = os.path.getsize(path) if data is None else len(data)
    try:
        with _open(path, data) as fh:
            if name.endswith(".obj"):  # count "f " lines in bounded chunks
                n, tail = 0, b"\n"
                while chunk := fh.read(1 << 24):
                    data = tail + chunk
                    n += data.count(b"\nf ")
                    tail = data[-2:]  # a match across the boundary starts in these 2 bytes
                return n
            head = fh.read(65536)
            if name.endswith(".stl"):
                if len(head) >= 84 and not head[:5].lower() == b"solid":
                    n = struct.unpack("<I", head[80:84])[0]
                    return n if 84 + 50 * n == size else None
                return None
            if name.endswith(".ply"):
                return _ply_faces(head)
            if name.endswith(".off"):
                return _off_faces(head)
            if name.endswith(".gltf"):
                fh.seek(0)
                return _gltf_faces(_gltf_doc(fh.read()))
            if name.endswith(".glb"):
                if len(head) < 20 or head[:4] != b"glTF":
                    return None
                length = struct.unpack("<I", head[12:16])[0]
                fh.seek(20)
                return _gltf_faces(_gltf_doc(fh.read(length)))
    except (OSError, ValueError, struct.error, AttributeError, TypeError):
        return None
    return None


def _check_truncated(path: str, data: bytes | None = None) -> None:
    """``truncated_file`` when a binary header declares more bytes than the file holds."""
    import struct

    name = path.lower()
    if not name.endswith((".glb", ".stl")):
        return
    size = os.path.getsize(path) if data is None else len(data)
    with _open(path, data) as fh:
        head = fh.read(84)
    if name.endswith(".glb") and len(head) >= 12 and head[:4] == b"glTF":
        declared = struct.unpack("<I", head[8:12])[0]
        if declared > size:
            raise LoadError(
                path, "truncated_file", f"header declares {declared} bytes, file has {size}"
            )
    if name.endswith(".stl") and len(head) == 84 and head[:5].lower() != b"solid":
        n = struct.unpack("<I", head[80:84])[0]
        if 84 + 50 * n > size:
            raise LoadError(
                path,
                "truncated_file",
                f"header declares {n} triangles ({84 + 50 * n} bytes), file has {size}",
            )


def precheck(
    path: str | os.PathLike, max_faces: int | None = None, data: bytes | None = None
) -> None:
    """Header checks before any parsing: ``truncated_file``, ``too_many_faces`` (LoadError).

    ``data``: the file's bytes when the caller has read them already (the file is not opened).
    """
    path = os.fspath(path)
    _check_truncated(path, data)
    if max_faces is not None:
        declared = precheck_faces(path, data)
        if declared is not None and declared > max_faces:
            raise LoadError(path, "too_many_faces", f"header declares {declared} > {max_faces}")


def load_mesh_safe(
    path: str | os.PathLike,
    max_faces: int | None = None,
    check_header: bool = True,
    times: dict | None = None,
    data: bytes | None = None,
    max_bytes: int | None = None,
) -> tuple[RawMesh, list]:
    """:func:`load_mesh` with a :class:`SafeResolver`, header prechecks and array checks.

    Returns the mesh and the references the resolver refused (the caller decides whether that
    rejects the file). ``check_header=False`` skips :func:`precheck` (run it yourself first).
    ``times``, ``data`` and ``max_bytes`` as in :func:`load_mesh`.

    Raises
    ------
    LoadError
        ``truncated_file``, ``too_many_faces``, ``load_error``, ``no_faces``,
        ``nonfinite_coords``, ``index_out_of_range``, ``too_large_file`` (an archive over
        ``max_bytes`` unpacked); ``unsafe_reference`` when a refused reference made loading
        fail.
    """
    path = os.fspath(path)
    if check_header:
        precheck(path, max_faces, data)
    resolver = SafeResolver(path)
    try:
        raw = load_mesh(path, resolver, times, data, max_faces, max_bytes)
    except LoadError as exc:
        # an archive's members say themselves which failure a refused reference caused
        archive = file_type(path) in _ARCHIVES
        if resolver.refused and exc.reason == "load_error" and not archive:
            raise LoadError(path, "unsafe_reference", "; ".join(resolver.refused)) from exc
        cause = exc.__cause__
        if isinstance(cause, IndexError) and "out of bounds" in str(cause):
            raise LoadError(path, "index_out_of_range", exc.detail) from exc
        if isinstance(cause, MemoryError):
            raise LoadError(path, "out_of_memory", exc.detail) from exc
        raise
    if max_faces is not None and len(raw.faces) > max_faces:
        raise LoadError(path, "too_many_faces", f"{len(raw.faces)} faces > {max_faces}")
    bad = ~np.isfinite(raw.vertices).all(axis=1)
    if bad.any():
        raise LoadError(path, "nonfinite_coords", f"{int(bad.sum())} vertices with NaN or inf")
    if raw.faces.min() < 0 or raw.faces.max() >= len(raw.vertices):
        raise LoadError(
            path,
            "index_out_of_range",
            f"face indices span [{raw.faces.min()}, {raw.faces.max()}], {len(raw.vertices)} vertices",
        )
    return raw, list(resolver.refused)
