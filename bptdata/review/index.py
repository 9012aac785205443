"""What a review looks at: every kept row and filter reject of a dataset, as column arrays.

:class:`ReviewIndex` reads only the small columns of the shards (never a mesh) and the rejects
table, so it answers the first page of a large dataset without loading its meshes. Items are
numbered the filter rejects first (rejects-table order), then the kept rows (shard order), so
that the shards can be read in the background while the page already shows what is read; an
item's number is the only handle the page has on it. The grid's order puts first the decisions worth
most: rows whose ``quality`` is nearest the dataset's ``[filters] min_quality``, then by reason.
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..dataset import DatasetError, load_manifest, rejects_path
from ..dataset.layout import remake_hint

#: the reject stage whose rows still have a mesh to look at (its file loaded and measured)
REVIEWED_STAGES = ("filter", "review")
#: the value of ``reason`` for a kept row
KEPT = "kept"
#: the small columns read of each shard: (name, type, value where a shard lacks it)
_KEPT_COLUMNS = [
    ("uid", pa.string(), ""),
    ("source", pa.string(), ""),
    ("root", pa.int32(), 0),
    ("num_faces", pa.int32(), 0),
    ("num_vertices", pa.int32(), 0),
    ("quality", pa.float32(), math.nan),
]
_MESHES_COLUMNS = [("file_sha256", pa.string(), ""), ("review_overrode", pa.string(), "")]
_TRAIN_COLUMNS = [("num_tokens", pa.int32(), -1)]


def _from_metrics(metrics: pa.Array, key: str, number: bool) -> np.ndarray | list:
    """One key of the rejects' JSON ``metrics`` column (written with sorted keys, NaN as
    null), read with one regular expression over the column instead of parsing each row."""
    value = r"-?[0-9][0-9.eE+-]*|null" if number else r'"[^"]*"'
    got = pc.extract_regex(metrics, f'"{key}": (?P<v>{value})').field("v")
    if not number:
        return [v[1:-1] if v else "" for v in got.to_pylist()]
    absent = pc.or_kleene(pc.equal(got, "null"), pc.equal(got, ""))  # "": the key is not there
    got = pc.if_else(absent, pa.scalar(None, pa.string()), got)
    return got.cast(pa.float64()).fill_null(math.nan).to_numpy(zero_copy_only=False)


def _folder(source: str, root_name: str) -> str:
    """The source folder a curator filters by: the input root's name and the first folder."""
    head = source.split("/", 1)[0] if "/" in source else ""
    return f"{root_name}/{head}" if head else root_name


class ReviewIndex:
    """The reviewable items of a meshes or training dataset, in column arrays.

    Parameters
    ----------
    dataset : path-like
        A finished meshes dataset (``bptdata ingest``) or training dataset (``bptdata
        tokenize``; its file sha256s, rejects and input folders come from its meshes dataset).

    Attributes
    ----------
    n : int
        Items: filter rejects, then kept rows (grows while :meth:`read_shards` runs).
    shard, row : (n,) int32
        Where a kept item's mesh is (index into :attr:`shards`, row in it); -1 for rejects.
    source, sha256, reason, detail, folder, uid : list of str, (n,)
    root : (n,) int32
        Index into :attr:`inputs`.
    faces, vertices, tokens : (n,) int64
        ``tokens`` is -1 where not known (a meshes dataset: counted with the thumbnail).
    quality : (n,) float64
        NaN where not measured.
    threshold : float
        The ``min_quality`` the dataset was filtered with.
    order : (n,) int64
        Item ids in the grid's order.
    """

    def __init__(self, dataset: str | os.PathLike, wait: bool = True, threads: int = 4):
        self.path = Path(dataset)
        self.manifest = load_manifest(self.path)
        self.kind = self.manifest.get("kind", "meshes")
        self.meshes_path = self.path
        if self.kind == "train":
            self.meshes_path = Path(self.manifest["inputs"]["meshes_dir"])
        meshes = self.manifest if self.kind != "train" else load_manifest(self.meshes_path)
        self.meshes_manifest = meshes
        self.inputs = list(meshes.get("inputs") or [])
        filters = (meshes.get("config") or {}).get("filters") or {}
        if "min_quality" in filters:
            self.threshold = float(filters["min_quality"])
        else:  # a dataset made without the key: the preset's default
            from ..ingest.config import FilterConfig  # late: ingest imports trimesh

            self.threshold = FilterConfig().min_quality
        self.shards = [self.path / s["path"] for s in self.manifest["shards"]]
        self.shards_read = 0
        self.lock = threading.RLock()
        self.on_grow: list = []  # called with (old n, new n) after items are added
        self._roots = [Path(p).name or p for p in self.inputs] or ["input"]
        self._cols: dict = {}
        self._add(self._rejects())
        if wait:
            self.read_shards(threads)

    @property
    def complete(self) -> bool:
        """Whether every shard has been read (:meth:`read_shards`)."""
        return self.shards_read == len(self.shards)

    def read_shards(self, threads: int = 4, first: int = 64) -> None:
        """Read the shards' small columns, adding their rows in chunks of ``first`` shards,
        then twice as many each time: a page asked for meanwhile sees what is read so far."""
        chunk = first
        while self.shards_read < len(self.shards):
            stop = min(len(self.shards), self.shards_read + chunk)
            self._add(self._kept(range(self.shards_read, stop), threads))
            self.shards_read = stop
            chunk *= 2

    def _add(self, part: dict) -> None:
        """Append items (ids of earlier items stay) and redo the order and the filters' codes."""
        part["folder"] = [
            _folder(s, self._roots[r] if r < len(self._roots) else "input")
            for s, r in zip(part["source"], part["root"].tolist())
        ]
        cols = {k: _cat(self._cols[k], v) for k, v in part.items()} if self._cols else part
        order = _order(cols, self.threshold)
        reasons, folders = sorted(set(cols["reason"])), sorted(set(cols["folder"]))
        reason_codes, folder_codes = (
            _codes(cols["reason"], reasons),
            _codes(cols["folder"], folders),
        )
        with self.lock:
            old = getattr(self, "n", 0)
            self._cols = cols
            self.n = len(cols["source"])
            self.shard, self.row = cols["shard"].astype(np.int32), cols["row"].astype(np.int32)
            self.source, self.sha256, self.uid = cols["source"], cols["sha256"], cols["uid"]
            self.reason, self.detail, self.folder = cols["reason"], cols["detail"], cols["folder"]
            self.root = cols["root"].astype(np.int32)
            self.faces, self.vertices = cols["faces"], cols["vertices"]
            self.tokens, self.quality = cols["tokens"], cols["quality"]
            self.review = cols["review"]
            self.order, self.reasons, self.folders = order, reasons, folders
            self._reason_codes, self._folder_codes = reason_codes, folder_codes
            for fn in self.on_grow:
                fn(old, self.n)

    # ------------------------------------------------------------------ reading
    def _kept(self, shards: range, threads: int) -> dict:
        wanted = _KEPT_COLUMNS + (_TRAIN_COLUMNS if self.kind == "train" else _MESHES_COLUMNS)

        def read(i: int) -> pa.Table:
            try:
                pf = pq.ParquetFile(self.shards[i])
                have = set(pf.schema_arrow.names)
                t = pf.read(columns=[c for c, _, _ in wanted if c in have], use_threads=False)
            except (OSError, pa.ArrowException) as exc:
                raise DatasetError(f"{self.shards[i]}: damaged or missing ({exc})") from None
            for c, type_, default in wanted:  # a column older datasets lack
                if c not in t.column_names:
                    t = t.append_column(c, pa.array([default] * t.num_rows, type_))
            return t.select([c for c, _, _ in wanted])

        with ThreadPoolExecutor(max(1, threads)) as pool:  # pyarrow reads without the GIL
            tables = list(pool.map(read, shards))
        counts = [t.num_rows for t in tables]
        n = sum(counts)
        t = (
            pa.concat_tables(tables)
            if tables
            else pa.table({c: pa.array([], ty) for c, ty, _ in wanted})
        )
        col = lambda c: t.column(c).to_pylist()  # noqa: E731
        ints = lambda c: t.column(c).cast(pa.int64()).fill_null(0).to_numpy()  # noqa: E731
        sha = self._train_sha256(col("uid")) if self.kind == "train" else col("file_sha256")
        return {
            "shard": np.repeat(np.arange(shards.start, shards.stop), counts),
            "row": np.concatenate([np.arange(c) for c in counts]) if n else np.zeros(0),
            "source": col("source"),
            "uid": col("uid"),
            "sha256": sha,
            "reason": [KEPT] * n,
            "detail": [""] * n,
            "review": col("review_overrode") if self.kind != "train" else [""] * n,
            "root": ints("root"),
            "faces": ints("num_faces"),
            "vertices": ints("num_vertices"),
            "tokens": ints("num_tokens") if self.kind == "train" else np.full(n, -1),
            "quality": t.column("quality").cast(pa.float64()).fill_null(math.nan).to_numpy(),
        }

    def _train_sha256(self, uids: list[str]) -> list[str]:
        """A training dataset's rows' file sha256, from its meshes dataset (by uid)."""
        by_uid: dict[str, str] = {}
        for s in load_manifest(self.meshes_path)["shards"]:
            t = pq.read_table(self.meshes_path / s["path"], columns=["uid", "file_sha256"])
            by_uid.update(zip(t.column("uid").to_pylist(), t.column("file_sha256").to_pylist()))
        return [by_uid.get(u, "") for u in uids]

    def _rejects(self) -> dict:
        p = rejects_path(self.meshes_path, self.meshes_manifest)
        try:  # ParquetFile, not read_rejects' read_table: that imports pyarrow.dataset (slow)
            t = pq.ParquetFile(p).read()
        except FileNotFoundError:
            t = None
        except (OSError, pa.ArrowException) as exc:
            raise DatasetError(
                f"{p}: damaged ({exc}); {remake_hint(self.meshes_manifest)}"
            ) from None
        if t is not None:
            t = t.filter(pc.is_in(t.column("stage"), pa.array(REVIEWED_STAGES)))
        n = 0 if t is None else t.num_rows
        if not n:
            empty = np.zeros(0, np.int64)
            return {
                "shard": empty,
                "row": empty,
                "source": [],
                "uid": [],
                "sha256": [],
                "reason": [],
                "detail": [],
                "review": [],
                "root": empty,
                "faces": empty,
                "vertices": empty,
                "tokens": empty,
                "quality": np.zeros(0),
            }
        m = t.column("metrics").combine_chunks()
        faces = _from_metrics(m, "num_faces", True)
        verts = _from_metrics(m, "num_vertices", True)
        return {
            "shard": np.full(n, -1),
            "row": np.arange(n),
            "source": t.column("source").to_pylist(),
            "uid": _from_metrics(m, "uid", False),
            "sha256": _from_metrics(m, "file_sha256", False),
            "reason": t.column("reason").to_pylist(),
            "detail": t.column("detail").to_pylist(),
            "review": [""] * n,
            "root": t.column("root").to_numpy().astype(np.int64),
            "faces": np.nan_to_num(faces, nan=0).astype(np.int64),
            "vertices": np.nan_to_num(verts, nan=0).astype(np.int64),
            "tokens": np.full(n, -1),
            "quality": _from_metrics(m, "quality", True),
        }

    # ------------------------------------------------------------------ order and pages
    def select(
        self,
        reasons: list[str] | None = None,
        folder: str | None = None,
        score_min: float | None = None,
        score_max: float | None = None,
        decided: np.ndarray | None = None,
        status: str = "all",
    ) -> np.ndarray:
        """Item ids in the grid's order that pass the filters.

        ``reasons``: keep items with one of these reasons (``kept`` for kept rows); ``folder``:
        one of :attr:`folders`; ``score_min``/``score_max``: a quality range (an unmeasured
        item is outside any range); ``status``: ``all``, ``undecided`` or ``decided``, read
        from ``decided`` ((n,) int8, 0 for no decision).
        """
        with self.lock:
            return self._select(reasons, folder, score_min, score_max, decided, status)

    def _select(self, reasons, folder, score_min, score_max, decided, status) -> np.ndarray:
        mask = np.ones(self.n, dtype=bool)
        if reasons:
            want = [self.reasons.index(r) for r in reasons if r in self.reasons]
            mask &= np.isin(self._reason_codes, want)
        if folder:
            k = self.folders.index(folder) if folder in self.folders else -1
            mask &= self._folder_codes == k
        if score_min is not None:
            mask &= self.quality >= score_min
        if score_max is not None:
            mask &= self.quality <= score_max
        if decided is not None and status != "all":
            mask &= (decided != 0) if status == "decided" else (decided == 0)
        return self.order[mask[self.order]]

    def item(self, i: int) -> dict:
        """What a card shows of item ``i`` (JSON-able)."""
        q = float(self.quality[i])
        return {
            "id": int(i),
            "source": self.source[i],
            "folder": self.folder[i],
            "reason": self.reason[i],
            "detail": self.detail[i],
            "faces": int(self.faces[i]),
            "vertices": int(self.vertices[i]),
            "tokens": int(self.tokens[i]) if self.tokens[i] >= 0 else None,
            "quality": None if math.isnan(q) else round(q, 4),
            "sha256": self.sha256[i],
            "overrode": self.review[i],
        }

    def input_path(self, i: int) -> tuple[str, str] | None:
        """The input file of item ``i`` and its root folder, from the manifest (None: unknown)."""
        r = int(self.root[i])
        if r >= len(self.inputs):
            return None
        root = self.inputs[r]
        folder = root if os.path.isdir(root) else os.path.dirname(root)
        return os.path.join(folder, self.source[i]), folder


def _order(cols: dict, threshold: float) -> np.ndarray:
    """Nearest the threshold first (unmeasured last), then by reason, then by source."""
    dist = np.abs(cols["quality"] - threshold)
    dist = np.where(np.isnan(dist), np.inf, dist)
    reason = _codes(cols["reason"], sorted(set(cols["reason"])))
    source = np.unique(np.asarray(cols["source"], dtype=object), return_inverse=True)[1]
    return np.lexsort((source, reason, dist))


def _cat(a, b):
    if isinstance(a, list):
        return list(a) + list(b)
    return np.concatenate([np.asarray(a), np.asarray(b)]).astype(
        np.float64 if np.asarray(a).dtype.kind == "f" else np.int64
    )


def _codes(values: list[str], vocab: list[str]) -> np.ndarray:
    pos = {v: k for k, v in enumerate(vocab)}
    return np.fromiter((pos[v] for v in values), dtype=np.int32, count=len(values))
