"""Load a mesh file with trimesh into plain (vertices, faces) arrays.

:func:`load_mesh` loads any file trimesh reads (archives through :mod:`bptdata.io.archives`),
scenes flattened with their node transforms as ``trimesh.load(path, force='mesh',
process=False)`` does in the reference. :func:`load_mesh_safe` adds what untrusted input needs:
a resolver that reads only inside the file's folder, the header prechecks, and checks of the
arrays trimesh returns.
"""

from __future__ import annotations

import io
import os
import time

import numpy as np
import trimesh

from .archives import load_archive
from .ply import ply_extra_faces
from .precheck import precheck
from .resolvers import SafeResolver
from .scene import (
    ARCHIVES,
    LoadError,
    RawMesh,
    file_type,
    fresh_ids,
    missing_package,
    scene_to_arrays,
)

#: formats read by their own loaders (not trimesh), each returning a RawMesh
NATIVE = frozenset({"fbx", "usd", "usda", "usdc", "usdz", "blend"})


def _load_native(path: str, kind: str, data: bytes | None, resolver, max_faces) -> RawMesh:
    """An FBX, USD or Blender file through its own package (imported here: an optional
    extra; ImportError when it is not installed)."""
    if data is None and kind != "usd":
        with open(path, "rb") as fh:
            data = fh.read()
    if kind == "fbx":
        from .fbx import load_fbx

        return load_fbx(path, data, max_faces)
    if kind == "blend":
        from .blend import load_blend

        return load_blend(path, data, max_faces)
    from .usd import load_usd

    root = getattr(resolver, "root", None) or os.path.dirname(os.path.realpath(path))
    return load_usd(path, root, max_faces)


__all__ = ["LoadError", "RawMesh", "load_mesh", "load_mesh_safe", "scene_to_arrays"]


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
        if kind in NATIVE:
            raw = _load_native(
                path, "usd" if kind.startswith("usd") else kind, data, resolver, max_faces
            )
            if len(raw.faces) == 0:
                raise LoadError(path, "no_faces", "the file holds no triangle faces")
            return raw
        with fresh_ids():
            if kind in ARCHIVES:  # members typed by their names, none dropped silently
                refused = getattr(resolver, "refused", None)
                scene = load_archive(path, kind, max_faces, refused, max_bytes)
            elif data is None:
                scene = trimesh.load_scene(path, resolver=resolver, process=False)
            else:
                source = io.BytesIO(data)
                scene = trimesh.load_scene(source, file_type=kind, resolver=resolver, process=False)
    except LoadError as exc:
        if exc.path:
            raise
        raise LoadError(path, exc.reason, exc.detail, exc.member) from exc.__cause__
    except Exception as exc:  # trimesh raises many types on bad input
        # trimesh's PLY parser fails on list rows of several lengths outside ``face``
        try:
            strips = _ply_strips(path, data, max_faces) if kind == "ply" else None
        except LoadError:  # not strips either: trimesh's error says what is wrong
            strips = None
        if strips is not None and len(strips.faces):
            return strips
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
    if len(raw.faces) == 0 and kind == "ply":  # triangle strips, which trimesh skips
        raw = _ply_strips(path, data, max_faces) or raw
    if len(raw.faces) == 0:
        raise LoadError(path, "no_faces", "the file holds no triangle faces")
    return raw


def _ply_strips(path: str, data: bytes | None, max_faces: int | None) -> RawMesh | None:
    """The triangles of a PLY whose faces trimesh skipped (:func:`ply_extra_faces`), or None."""
    try:
        if data is None:
            with open(path, "rb") as fh:
                data = fh.read()
        got = ply_extra_faces(data)
    except MemoryError:
        raise
    except (ValueError, KeyError, IndexError, UnicodeError) as exc:  # not a PLY it reads
        raise LoadError(path, "load_error", f"PLY: {type(exc).__name__}: {exc}") from exc
    if got is None:
        return None
    if max_faces is not None and len(got[1]) > max_faces:
        raise LoadError(path, "too_many_faces", f"{len(got[1])} faces > {max_faces}")
    return RawMesh(*got)


def load_mesh_safe(
    path: str | os.PathLike,
    max_faces: int | None = None,
    check_header: bool = True,
    times: dict | None = None,
    data: bytes | None = None,
    max_bytes: int | None = None,
    resolver=None,
) -> tuple[RawMesh, list]:
    """:func:`load_mesh` with a :class:`SafeResolver`, header prechecks and array checks.

    Returns the mesh and the references the resolver refused (the caller decides whether that
    rejects the file). ``check_header=False`` skips :func:`precheck` (run it yourself first).
    ``times``, ``data`` and ``max_bytes`` as in :func:`load_mesh`. ``resolver``: another
    resolver with a ``refused`` list (an archive member's :class:`ArchiveResolver`).

    Raises
    ------
    LoadError
        ``truncated_file``, ``too_many_faces``, ``load_error``, ``no_faces``,
        ``nonfinite_coords``, ``index_out_of_range``, ``too_large_file`` (an archive over
        ``max_bytes`` unpacked); ``unsafe_reference`` when a refused reference made loading
        fail; ``missing_package`` when the format needs an optional package.
    """
    path = os.fspath(path)
    if check_header:
        precheck(path, max_faces, data)
    resolver = SafeResolver(path) if resolver is None else resolver
    try:
        raw = load_mesh(path, resolver, times, data, max_faces, max_bytes)
    except LoadError as exc:
        # an archive's members say themselves which failure a refused reference caused
        archive = file_type(path) in ARCHIVES
        if resolver.refused and exc.reason == "load_error" and not archive:
            raise LoadError(path, "unsafe_reference", "; ".join(resolver.refused)) from exc
        cause = exc.__cause__
        if isinstance(cause, IndexError) and "out of bounds" in str(cause):
            raise LoadError(path, "index_out_of_range", exc.detail) from exc
        if isinstance(cause, MemoryError):
            raise LoadError(path, "out_of_memory", exc.detail) from exc
        if isinstance(cause, ImportError):
            raise missing_package(path, exc.detail, exc.member) from exc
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
