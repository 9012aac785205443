"""A review item's mesh, by item number: read from its shard, or re-read from its input file.

A kept row's mesh is in its shard (one row group read). A filter reject's is not stored, so it
is loaded again from the input file the manifest names, in a sandbox child as ingest loads it,
and only if the file still has the sha256 ingest recorded. The path comes from the dataset,
never from a request. Thumbnails (:func:`bptdata.stats.render.render_mesh`) and BPT token
counts are made on first request and cached under the dataset's ``.review-cache/`` folder.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import threading
from pathlib import Path

import numpy as np

from ..dataset import columns_of, read_rows
from ..io.open import inside
from .index import ReviewIndex

#: the cache folder inside the dataset folder
CACHE_DIR = ".review-cache"
#: thumbnail size in pixels; part of the cache key with the renderer's settings
THUMB_SIZE = 160
_THUMB_KEY = f"v1-{THUMB_SIZE}"


class MeshUnavailable(Exception):
    """An item's mesh cannot be shown (its input file changed or is gone); one line why."""


def _load_input(
    path: str,
    root: str,
    sha256: str,
    max_bytes: int,
    max_faces: int,
    bits: int,
    drop_duplicates: bool,
):
    """In a sandbox child: the quantized mesh of an input file, if its bytes are still
    ``sha256`` (else the reason as a string)."""
    from ..ingest.process import read_input
    from ..io.load import LoadError, load_mesh_safe, precheck
    from ..quantize import preprocess

    try:
        data = read_input(path, root, max_bytes)
        if hashlib.sha256(data).hexdigest() != sha256:
            return "the input file changed since it was ingested"
        precheck(path, max_faces, data)
        raw, _ = load_mesh_safe(path, max_faces, False, None, data, max_bytes)
    except LoadError as exc:
        return f"{exc.reason}: {exc.detail}"
    q = preprocess(raw.vertices, raw.faces, bits, drop_duplicates)
    return np.asarray(q.vertices, np.int16), np.asarray(q.faces, np.int32)


class MeshStore:
    """Meshes, thumbnails and token counts of a :class:`ReviewIndex`'s items (thread-safe)."""

    def __init__(self, index: ReviewIndex, cache: str | os.PathLike | None = None):
        self.index = index
        self.cache = Path(cache) if cache is not None else index.path / CACHE_DIR
        self._box = None
        self._box_lock = threading.Lock()
        self._tokens: dict[int, int] = {}
        load = (index.meshes_manifest.get("config") or {}).get("load") or {}
        quant = (index.meshes_manifest.get("config") or {}).get("quantize") or {}
        self._limits = (
            int(load.get("max_file_bytes", 256 << 20)),
            int(load.get("max_faces", 500_000)),
            int(quant.get("bits", 7)),
            bool(quant.get("drop_duplicate_faces", True)),
        )
        self._timeout = float(load.get("timeout_s", 60.0))
        self._memory = int(load.get("max_memory_mb", 8192))

    def mesh(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Item ``i``'s quantized mesh: vertices (V, 3) int16, faces (F, 3) int32.

        Raises
        ------
        MeshUnavailable
            When a reject's input file is gone, changed, or no longer loads.
        """
        ix = self.index
        if ix.shard[i] >= 0:
            t = read_rows(
                ix.shards[ix.shard[i]], int(ix.row[i]), int(ix.row[i]) + 1, ["vertices", "faces"]
            )
            cols = columns_of(t)
            return cols["vertices"][0], cols["faces"][0]
        where = ix.input_path(i)
        if where is None or not ix.sha256[i]:
            raise MeshUnavailable("the dataset does not say where its input file is")
        path, root = where
        if not inside(os.path.realpath(path), os.path.realpath(root)):
            raise MeshUnavailable("its input path leads out of the input folder")
        got = self._sandboxed(_load_input, (path, root, ix.sha256[i], *self._limits))
        if isinstance(got, str):
            raise MeshUnavailable(f"{ix.source[i]}: {got}")
        return got

    def _sandboxed(self, fn, args):
        from ..run.sandbox import Sandbox

        with self._box_lock:  # one child, one load at a time: a crash or hang costs the load
            if self._box is None:
                self._box = Sandbox(self._memory, ("fast_simplification",))
            out = self._box.call(fn, args, self._timeout)
        if out.status != "ok":
            return f"{out.status} while loading it again ({out.detail})"
        return out.value

    def close(self) -> None:
        with self._box_lock:
            if self._box is not None:
                self._box.close(wait=False)
                self._box = None

    def thumbnail(self, i: int) -> dict:
        """``{"png": base64 PNG, "tokens": BPT token count}`` of item ``i``, cached on disk by
        the file's sha256 (or the row's uid) and the renderer's settings."""
        from ..codec import encode
        from ..stats.render import render_mesh

        key = self.index.sha256[i] or self.index.uid[i] or f"item-{i}"
        path = self.cache / "thumbs" / f"{_THUMB_KEY}-{key}.json"
        try:
            got = json.loads(path.read_text())
        except (OSError, ValueError):
            got = None
        if got is None:
            v, f = self.mesh(i)
            buf = io.BytesIO()
            img = render_mesh(v.astype(np.float64), f, THUMB_SIZE, supersample=1)
            img.save(buf, format="PNG", optimize=True)
            tokens = len(encode(v, f)) if len(f) else 0
            got = {"png": base64.b64encode(buf.getvalue()).decode(), "tokens": tokens}
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + f".{threading.get_ident()}.tmp")
            tmp.write_text(json.dumps(got))
            os.replace(tmp, path)
        self._tokens[i] = got["tokens"]
        return got

    def tokens(self, i: int) -> int | None:
        """Item ``i``'s token count when known (the dataset's, or counted with its thumbnail)."""
        t = int(self.index.tokens[i])
        return t if t >= 0 else self._tokens.get(i)

    def mesh_bytes(self, i: int) -> bytes:
        """Item ``i``'s mesh for the page's viewer: little-endian uint32 V, uint32 F, then V*3
        int16 quantized coordinates (padded to 4 bytes), then F*3 uint32 indices."""
        v, f = self.mesh(i)
        head = np.array([len(v), len(f)], "<u4").tobytes()
        coords = np.asarray(v, "<i2").tobytes()
        coords += b"\0" * (-len(coords) % 4)
        return head + coords + np.asarray(f, "<u4").tobytes()
