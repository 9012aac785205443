"""The tokenize stage: a meshes dataset to a training dataset (:mod:`.stage`)."""

from .stage import (
    SHARD_ROWS,
    TRAIN_ROW_GROUP_ROWS,
    TRAIN_SCHEMA,
    TokenizeConfig,
    TokenizeError,
    TokenizeStage,
    summary,
    tokenize_dataset,
    tokenize_mesh,
    tokenize_unit,
)

__all__ = [
    "SHARD_ROWS",
    "TRAIN_ROW_GROUP_ROWS",
    "TRAIN_SCHEMA",
    "TokenizeConfig",
    "TokenizeError",
    "TokenizeStage",
    "summary",
    "tokenize_dataset",
    "tokenize_mesh",
    "tokenize_unit",
]
