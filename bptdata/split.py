"""The validation split: which rows ``bptdata train`` holds out, decided by a row's group.

A row is in the validation split when a stable hash of its :func:`split_key` falls below the
validation fraction (:func:`is_val`). The key is the row's near-duplicate ``group`` where the
dataset has that column (``bptdata ingest`` with ``[neardup]`` on), else its uid, so every
member of a group lands in the same split and no validation mesh has a near-copy in training.
:func:`split_sizes` counts rows and groups per split (``bptdata train`` and ``bptdata stats``
print them). No torch here: the statistics use it too.
"""

from __future__ import annotations

from collections.abc import Iterable

from .points import uid_seed

#: the share of rows held out when a training config does not say (TrainConfig's default)
VAL_FRACTION = 0.01
#: the columns a split is decided from (``group`` only where the shards have it)
SPLIT_COLUMNS = ["uid", "num_tokens", "group"]


def is_val(key: str, fraction: float) -> bool:
    """Whether ``key`` (a :func:`split_key`) is in the validation split: a stable hash of it
    below ``fraction``."""
    return fraction > 0 and uid_seed(key, salt=0x7A1) / 2.0**64 < fraction


def split_key(row: dict) -> str:
    """What a row's split is drawn from: its near-duplicate ``group`` where the dataset has
    that column, else its uid (a group's members all land in the same split)."""
    return row.get("group") or row["uid"]


def split_sizes(keys: Iterable[str], fraction: float = VAL_FRACTION) -> dict:
    """Rows and groups (distinct keys) per split, over the :func:`split_key` of every row.

    Returns
    -------
    dict: ``fraction``, and ``train`` and ``val``, each ``{"rows", "groups"}``.
    """
    rows = {"train": 0, "val": 0}
    groups: dict[str, set] = {"train": set(), "val": set()}
    for key in keys:
        split = "val" if is_val(key, fraction) else "train"
        rows[split] += 1
        groups[split].add(key)
    out = {s: {"rows": rows[s], "groups": len(groups[s])} for s in ("train", "val")}
    return {"fraction": fraction, **out}
