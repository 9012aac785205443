"""The training data stream: batches of (start + tokens, tokens + EOS, points) from a training
dataset's shards.

:class:`TokenStream` is an ``IterableDataset``. Work units (the rows of a row group that the split uses, or single
rows when there are fewer such groups than readers) go to DDP ranks and loader workers
round-robin, so no two readers see the same row and every reader has rows when there are as many
rows as readers. It shuffles units per epoch and rows through a buffer, draws
``num_points`` of the stored points per sample, optionally augments (per-axis scale,
re-quantize, re-tokenize) and batches by a token budget. Every random choice about a sample is
seeded by (seed, epoch, uid), so a resumed run sees the same batches as an uninterrupted one.
Validation rows are held out by a hash of their :func:`~bptdata.split.split_key`
(:func:`~bptdata.split.is_val`): a near-duplicate ``group`` where the dataset has that column,
else the uid.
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
from ..split import SPLIT_COLUMNS, is_val, split_key
from .model import BOS, EOS, IGNORE, PAD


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
    dict with, per split (``train``, ``val``): ``rows``, ``groups`` (distinct
    near-duplicate groups, :func:`~bptdata.split.split_key`), ``used``, ``too_long`` and
    ``longest`` (tokens of its longest row); ``split_by`` (``group``, or ``uid`` where the
    dataset has no group column), ``val_fraction``; and ``context`` (the tokens a row may have) and
    ``fit_max_len`` (the ``tokenize --max-len`` that would make every row fit: the context).
    """
    counts = {s: {"rows": 0, "used": 0, "too_long": 0, "longest": 0} for s in ("train", "val")}
    keys: dict[str, set] = {"train": set(), "val": set()}
    grouped = False
    manifest = load_manifest(data_dir)
    for s in manifest["shards"]:
        shard = Path(data_dir) / s["path"]
        try:
            pf = pq.ParquetFile(shard)
            cols = [c for c in SPLIT_COLUMNS if c in pf.schema_arrow.names]
            grouped = grouped or "group" in cols
            rows = pf.read(columns=cols).to_pylist()
        except pa.ArrowException as exc:
            raise damaged(shard, exc, manifest) from None
        for row in rows:
            n = row["num_tokens"]
            key = split_key(row)
            split = "val" if is_val(key, val_fraction) else "train"
            c = counts[split]
            keys[split].add(key)
            c["rows"] += 1
            c["longest"] = max(c["longest"], n)
            if n + 2 > max_len:
                c["too_long"] += 1
            else:
                c["used"] += 1
    for split, k in keys.items():
        counts[split]["groups"] = len(k)
    counts["split_by"] = "group" if grouped else "uid"
    counts["val_fraction"] = val_fraction
    counts["context"] = max_len - 2
    counts["fit_max_len"] = max_len - 2
    return counts


def describe_counts(counts: dict) -> str:
    """The split's sizes; one line per split: rows used and skipped; how to use every row."""
    t, v = counts["train"], counts["val"]
    lines = [
        f"split by {counts['split_by']} (val_fraction {counts['val_fraction']:g}): train "
        f"{t['rows']} rows in {t['groups']} groups, val {v['rows']} rows in {v['groups']} groups"
    ]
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


def _read_rows(shard: Path, group: int, rows: tuple[int, ...], columns: list[str]) -> list[dict]:
    """Rows ``rows`` (indices within the group) of one row group as dicts of numpy arrays."""
    try:
        table = pq.ParquetFile(shard).read_row_group(group, columns=columns)
    except pa.ArrowException as exc:
        raise damaged(shard, exc) from None
    return rows_of(table.take(list(rows)))


class TokenStream(IterableDataset):
    """Batches of (BOS + tokens, tokens + EOS, points) from a training dataset.

    Parameters
    ----------
    data_dir : path
        A finished training dataset (``bptdata tokenize``).
    model : ModelConfig or ReleaseConfig
        Its ``block_size`` (the longest sequence incl. BOS and EOS; longer rows are skipped) and
        ``num_points`` (points drawn without replacement from each row's stored points).
    train : TrainConfig
        ``val_fraction`` (rows whose uid hashes below it are "val"), ``batch_tokens`` and
        ``max_batch`` (a batch closes before its padded size, rows x longest, would pass
        ``batch_tokens`` or its rows ``max_batch``), ``seed``; on the train split also
        ``shuffle``, ``shuffle_buffer``, ``augment`` and ``scale_low``/``scale_high``.
    split : {"train", "val"}
    rank, world : int
        This DDP rank and the number of ranks.
    skip : int
        Batches of this rank's stream to skip (a resumed run skips those it trained on).
    repeat : bool, optional
        Loop over epochs forever, or stop after one pass; by default the train split repeats.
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
        model,
        train,
        split: str = "train",
        rank: int = 0,
        world: int = 1,
        skip: int = 0,
        repeat: bool | None = None,
        verify: bool = True,
    ):
        super().__init__()
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        self.data_dir = Path(data_dir)
        manifest = verify_dataset(data_dir) if verify else load_manifest(data_dir)
        self.shards = [self.data_dir / s["path"] for s in manifest["shards"]]
        self.split, self.cfg = split, train
        self.max_len, self.num_points = model.block_size, model.num_points
        on_train = split == "train"
        self.shuffle = train.shuffle and on_train
        self.augment = train.augment and on_train
        self.rank, self.world, self.skip = rank, world, skip
        self.repeat = on_train if repeat is None else repeat
        self.groups = self._usable_rows(manifest)
        self.columns = ["uid", "tokens", "points", "normals"]
        if self.augment:
            self.columns += ["vertices", "faces"]

    def _usable_rows(self, manifest: dict) -> list[tuple[int, int, tuple[int, ...]]]:
        """(shard, row group, indices of its rows of this split that fit the context), for
        the groups that have any: read off the :data:`SPLIT_COLUMNS`."""
        out = []
        for si, shard in enumerate(self.shards):
            try:
                pf = pq.ParquetFile(shard)
                for g in range(pf.metadata.num_row_groups):
                    cols = [c for c in SPLIT_COLUMNS if c in pf.schema_arrow.names]
                    table = pf.read_row_group(g, columns=cols).to_pylist()
                    rows = tuple(
                        i
                        for i, row in enumerate(table)
                        if is_val(split_key(row), self.cfg.val_fraction) == (self.split == "val")
                        and row["num_tokens"] + 2 <= self.max_len
                    )
                    if rows:
                        out.append((si, g, rows))
            except pa.ArrowException as exc:
                raise damaged(shard, exc, manifest) from None
        return out

    @property
    def num_rows(self) -> int:
        """Rows of the split that fit the context: at most this many readers get rows."""
        return sum(len(rows) for _, _, rows in self.groups)

    def units(self, readers: int) -> list[tuple[int, int, tuple[int, ...]]]:
        """Work units (shard, row group, rows): row groups, or single rows if too few groups,
        so that every reader gets rows whenever there are at least ``readers`` rows."""
        if len(self.groups) >= readers:
            return self.groups
        return [(si, g, (r,)) for si, g, rows in self.groups for r in rows]

    def _samples(self, reader: int, readers: int) -> Iterator[tuple[int, dict]]:
        """(epoch, row) of this reader's rows of the split, forever (or one epoch)."""
        units = self.units(readers)
        mine = len(units[reader::readers])
        if self.repeat and not mine:
            raise DatasetError(
                f"{self.data_dir}: {self.num_rows} {self.split} rows that fit the context "
                f"({self.max_len - 2} tokens) for {readers} readers; use fewer ranks or loader "
                "workers (--workers), more data, or tokenize with a matching --max-len"
            )
        epoch = 0
        while True:
            order = list(range(len(units)))
            if self.shuffle:
                np.random.default_rng([self.cfg.seed, epoch, 0x5EED]).shuffle(order)
            for k in order[reader::readers]:
                si, g, rows = units[k]
                for row in _read_rows(self.shards[si], g, rows, self.columns):
                    yield epoch, row
            if not self.repeat:
                return
            epoch += 1

    def _prepare(self, epoch: int, row: dict) -> dict:
        """Sequence and points of one row, augmented when asked (seeded by seed, epoch, uid)."""
        rng = np.random.default_rng([self.cfg.seed, epoch, uid_seed(row["uid"])])
        tokens, points, normals = row["tokens"], row["points"], row["normals"]
        if self.augment:
            scale = rng.uniform(self.cfg.scale_low, self.cfg.scale_high, size=3)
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
        rng = np.random.default_rng([self.cfg.seed, reader, 0xB0F])
        size = self.cfg.shuffle_buffer
        buf: list[tuple[int, dict]] = []
        for item in samples:
            if not self.shuffle or size <= 1:
                yield item
                continue
            buf.append(item)
            if len(buf) >= size:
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
                (len(batch) + 1) * max(longest, n) > self.cfg.batch_tokens
                or len(batch) >= self.cfg.max_batch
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
