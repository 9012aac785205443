"""The training data stream: batches of (start + tokens, tokens + EOS, points) from a training
dataset's shards.

:class:`TokenStream` is an ``IterableDataset``. Work units (row groups, or single rows when
there are fewer row groups than readers) go to DDP ranks and loader workers round-robin, so no
two readers see the same row. It shuffles units per epoch and rows through a buffer, draws
``num_points`` of the stored points per sample, optionally augments (per-axis scale,
re-quantize, re-tokenize) and batches by a token budget. Every random choice about a sample is
seeded by (seed, epoch, uid), so a resumed run sees the same batches as an uninterrupted one.
Validation rows are held out by a hash of their :func:`split_key` (:func:`is_val`): the
near-duplicate group where the dataset has one, so no validation mesh has a copy in training.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..codec import encode
from ..dataset import DatasetError, damaged, load_manifest, rows_of, verify_dataset
from ..points import uid_seed
from ..quantize import dequantize, preprocess
from .model import BOS, EOS, IGNORE, PAD


def is_val(uid: str, fraction: float) -> bool:
    """Whether ``uid`` is in the validation split (a stable hash of the uid below ``fraction``)."""
    return fraction > 0 and uid_seed(uid, salt=0x7A1) / 2.0**64 < fraction


#: the columns count_rows reads (``group`` only where the shards have it)
SPLIT_COLUMNS = ["uid", "num_tokens", "group"]


def split_key(row: dict) -> str:
    """What a row's split is drawn from: its near-duplicate ``group`` where the dataset has
    that column, else its uid (a group's members all land in the same split)."""
    return row.get("group") or row["uid"]


def augment_scale(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    scale: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scale a quantized mesh per axis, re-quantize, re-tokenize; move its points along.

    Parameters
    ----------
    vertices : (V, 3) int16, faces : (F, 3) int32
        The stored quantized mesh.
    points, normals : (N, 3) float
        Its stored surface points and normals in ``[-1, 1]``.
    scale : (3,) float
        Per-axis factors (0.95-1.05 in the release).

    Returns
    -------
    tokens : (T,) int32
        BPT tokens of the scaled mesh after the reference preprocessing.
    points, normals : (N, 3) float32
        The same surface points in the scaled mesh's normalized frame (normals re-normalized).
    """
    v = dequantize(vertices).astype(np.float64) * scale  # (V, 3)
    q = preprocess(v, faces)
    # preprocess centres the bounding box and scales its largest extent to 2 * 0.95
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre, s = (lo + hi) / 2.0, 2.0 * 0.95 / ((hi - lo).max() + 1e-6)
    p = ((points * scale - centre) * s).astype(np.float32)
    n = normals / scale  # normals transform by the inverse transpose
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return encode(q.vertices, q.faces), p, n.astype(np.float32)


def count_rows(data_dir, max_len: int, val_fraction: float) -> dict:
    """What a run on ``data_dir`` uses: per split, rows used and skipped as too long.

    Reads only the ``uid``, ``num_tokens`` and (where present) ``group`` columns. ``max_len`` is the model's context
    (block_size, BOS and EOS included).

    Returns
    -------
    dict with, per split (``train``, ``val``): ``rows``, ``used``, ``too_long`` and
    ``longest`` (tokens of its longest row); and ``context`` (the tokens a row may have) and
    ``fit_max_len`` (the ``tokenize --max-len`` that would make every row fit: the context).
    """
    counts = {s: {"rows": 0, "used": 0, "too_long": 0, "longest": 0} for s in ("train", "val")}
    manifest = load_manifest(data_dir)
    for s in manifest["shards"]:
        shard = Path(data_dir) / s["path"]
        try:
            names = pq.ParquetFile(shard).schema_arrow.names
            t = pq.read_table(shard, columns=[c for c in SPLIT_COLUMNS if c in names])
        except pa.ArrowException as exc:
            raise damaged(shard, exc, manifest) from None
        for row in t.to_pylist():
            n = row["num_tokens"]
            c = counts["val" if is_val(split_key(row), val_fraction) else "train"]
            c["rows"] += 1
            c["longest"] = max(c["longest"], n)
            if n + 2 > max_len:
                c["too_long"] += 1
            else:
                c["used"] += 1
    counts["context"] = max_len - 2
    counts["fit_max_len"] = max_len - 2
    return counts


def describe_counts(counts: dict) -> str:
    """One line per split: rows used and skipped, and how to use every row."""
    lines = []
    for split in ("train", "val"):
        c = counts[split]
        if not c["rows"]:
            continue
        line = f"{split}: {c['used']} of {c['rows']} rows used"
        if c["too_long"]:
            line += (
                f", {c['too_long']} skipped as longer than the context ({counts['context']} "
                f"tokens; the longest has {c['longest']})"
            )
        lines.append(line)
    if any(counts[s]["too_long"] for s in ("train", "val")):
        lines.append(
            f"to use every row: tokenize with --max-len {counts['fit_max_len']}, or train a "
            f"config whose block_size is at least {max(counts[s]['longest'] for s in ('train', 'val')) + 2}"
        )
    return "\n".join(lines)


def _read_rows(shard: Path, group: int, start: int, stop: int, columns: list[str]) -> list[dict]:
    """Rows ``[start, stop)`` of one row group as dicts of numpy arrays."""
    try:
        table = pq.ParquetFile(shard).read_row_group(group, columns=columns)
    except pa.ArrowException as exc:
        raise damaged(shard, exc) from None
    return rows_of(table.slice(start, stop - start))


class TokenStream(IterableDataset):
    """Batches of (BOS + tokens, tokens + EOS, points) from a training dataset.

    Parameters
    ----------
    data_dir : path
        A finished training dataset (``bptdata tokenize``).
    split : {"train", "val"}
        Rows whose split_key (group, else uid) hashes below ``val_fraction`` are "val", the rest "train".
    max_len : int
        Longest sequence incl. BOS and EOS (the model's block_size); longer rows are skipped.
    num_points : int
        Points drawn (without replacement) from each row's stored points.
    batch_tokens, max_batch : int
        A batch closes before its padded size (rows x longest) would pass ``batch_tokens`` or
        its rows ``max_batch``.
    rank, world : int
        This DDP rank and the number of ranks.
    skip : int
        Batches of this rank's stream to skip (a resumed run skips those it trained on).
    repeat : bool
        Loop over epochs forever (training) or stop after one pass (validation).
    verify : bool
        Check every shard against the manifest's sha256 first (once per file and process).

    Yields
    ------
    dict with ``idx`` (B, T) int64 (BOS first, PAD after the end), ``targets`` (B, T) int64
    (EOS last, IGNORE after), ``points`` (B, num_points, 6) float32 (xyz, normal) and
    ``uids`` (list of B str).
    """

    def __init__(
        self,
        data_dir,
        split: str = "train",
        val_fraction: float = 0.0,
        max_len: int = 10000,
        num_points: int = 4096,
        batch_tokens: int = 4096,
        max_batch: int = 32,
        shuffle: bool = True,
        shuffle_buffer: int = 256,
        augment: bool = False,
        scale_range: tuple[float, float] = (0.95, 1.05),
        seed: int = 0,
        rank: int = 0,
        world: int = 1,
        skip: int = 0,
        repeat: bool = True,
        verify: bool = True,
    ):
        super().__init__()
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        self.data_dir = Path(data_dir)
        manifest = verify_dataset(data_dir) if verify else load_manifest(data_dir)
        self.shards = [self.data_dir / s["path"] for s in manifest["shards"]]
        self.groups = []  # (shard index, row group, rows)
        for si, shard in enumerate(self.shards):
            try:
                md = pq.ParquetFile(shard).metadata
            except pa.ArrowException as exc:
                raise damaged(shard, exc, manifest) from None
            for g in range(md.num_row_groups):
                self.groups.append((si, g, md.row_group(g).num_rows))
        self.split, self.val_fraction = split, val_fraction
        self.max_len, self.num_points = max_len, num_points
        self.batch_tokens, self.max_batch = batch_tokens, max_batch
        self.shuffle, self.shuffle_buffer = shuffle, shuffle_buffer
        self.augment, self.scale_range = augment, scale_range
        self.seed, self.rank, self.world, self.skip, self.repeat = seed, rank, world, skip, repeat
        self.columns = ["uid", "tokens", "points", "normals"]
        if augment:
            self.columns += ["vertices", "faces"]
        if self.shards and "group" in pq.ParquetFile(self.shards[0]).schema_arrow.names:
            self.columns.append("group")  # the split follows near-duplicate groups

    def units(self, readers: int) -> list[tuple[int, int, int, int]]:
        """Work units (shard, row group, start, stop): row groups, or rows if too few groups."""
        if len(self.groups) >= readers:
            return [(si, g, 0, n) for si, g, n in self.groups]
        return [(si, g, r, r + 1) for si, g, n in self.groups for r in range(n)]

    def _samples(self, reader: int, readers: int) -> Iterator[tuple[int, dict]]:
        """(epoch, row) of this reader's rows of the split, forever (or one epoch)."""
        units = self.units(readers)
        epoch = 0
        while True:
            order = list(range(len(units)))
            if self.shuffle:
                np.random.default_rng([self.seed, epoch, 0x5EED]).shuffle(order)
            found = 0
            for k in order[reader::readers]:
                si, g, start, stop = units[k]
                for row in _read_rows(self.shards[si], g, start, stop, self.columns):
                    if is_val(split_key(row), self.val_fraction) != (self.split == "val"):
                        continue
                    if len(row["tokens"]) + 2 > self.max_len:
                        continue  # does not fit the context (with BOS and EOS)
                    found += 1
                    yield epoch, row
            if not self.repeat:
                return
            if not found:
                raise DatasetError(
                    f"{self.data_dir}: reader {reader} of {readers} got no {self.split} rows "
                    f"that fit the context ({self.max_len - 2} tokens); use fewer ranks or "
                    "loader workers, more data, or tokenize with a matching --max-len"
                )
            epoch += 1

    def _prepare(self, epoch: int, row: dict) -> dict:
        """Sequence and points of one row, augmented when asked (seeded by seed, epoch, uid)."""
        rng = np.random.default_rng([self.seed, epoch, uid_seed(row["uid"])])
        tokens, points, normals = row["tokens"], row["points"], row["normals"]
        if self.augment:
            scale = rng.uniform(self.scale_range[0], self.scale_range[1], size=3)
            t, p, n = augment_scale(row["vertices"], row["faces"], points, normals, scale)
            if len(t) + 2 <= self.max_len:  # else keep the stored stream
                tokens, points, normals = t, p, n
        n = len(points)
        pick = rng.choice(n, self.num_points, replace=n < self.num_points)
        pts = np.concatenate([points[pick], normals[pick]], axis=1).astype(np.float32)
        seq = np.concatenate([[BOS], np.asarray(tokens, dtype=np.int64), [EOS]])
        return {"uid": row["uid"], "seq": seq, "points": pts}

    def _shuffled(
        self, samples: Iterator[tuple[int, dict]], reader: int
    ) -> Iterator[tuple[int, dict]]:
        """(epoch, row) through a shuffle buffer."""
        rng = np.random.default_rng([self.seed, reader, 0xB0F])
        buf: list[tuple[int, dict]] = []
        for item in samples:
            if not self.shuffle or self.shuffle_buffer <= 1:
                yield item
                continue
            buf.append(item)
            if len(buf) >= self.shuffle_buffer:
                i = int(rng.integers(len(buf)))
                buf[i], buf[-1] = buf[-1], buf[i]
                yield buf.pop()
        rng.shuffle(buf)
        yield from buf

    def _batches(self, samples: Iterator[tuple[int, dict]]) -> Iterator[list[tuple[int, dict]]]:
        """Group rows by the token budget of their stored streams (augmentation moves a
        stream's length by a few percent; the budget is not re-checked after it)."""
        batch: list[tuple[int, dict]] = []
        longest = 0
        for item in samples:
            n = len(item[1]["tokens"]) + 1
            if batch and (
                (len(batch) + 1) * max(longest, n) > self.batch_tokens
                or len(batch) >= self.max_batch
            ):
                yield batch
                batch, longest = [], 0
            batch.append(item)
            longest = max(longest, n)
        if batch:
            yield batch

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        reader, readers = self.rank * workers + worker, self.world * workers
        # the loader takes batches from its workers in turn: worker w made batches w, w+K, ...
        skip = (self.skip - worker + workers - 1) // workers if self.skip > worker else 0
        stream = self._batches(self._shuffled(self._samples(reader, readers), reader))
        for i, batch in enumerate(stream):
            if i >= skip:  # skipped batches are never augmented nor given points: cheap
                yield collate([self._prepare(epoch, row) for epoch, row in batch])


def collate(batch: list[dict]) -> dict:
    """Pad a list of samples into tensors (see :class:`TokenStream` for the layout)."""
    T = max(len(s["seq"]) for s in batch) - 1
    idx = torch.full((len(batch), T), PAD, dtype=torch.long)
    targets = torch.full((len(batch), T), IGNORE, dtype=torch.long)
    for i, s in enumerate(batch):
        seq = torch.from_numpy(s["seq"])
        idx[i, : len(seq) - 1] = seq[:-1]
        targets[i, : len(seq) - 1] = seq[1:]
    points = torch.from_numpy(np.stack([s["points"] for s in batch]))
    return {"idx": idx, "targets": targets, "points": points, "uids": [s["uid"] for s in batch]}
