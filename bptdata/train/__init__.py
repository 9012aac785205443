"""The trainer and sampler (the ``train`` extra: torch).

>>> from bptdata.train import train, sample, evaluate  # doctest: +SKIP

Names are imported from their modules when first used, so ``bptdata.train.eval`` (no torch)
does not import torch.
"""

from importlib import import_module

#: public name -> the module that defines it
_EXPORTS = {
    "train": "loop",
    "TrainConfig": "config",
    "load_config": "config",
    "load_checkpoint": "checkpoint",
    "checkpoint_steps": "checkpoint",
    "TokenStream": "data",
    "MeshTransformer": "model",
    "ModelConfig": "model",
    "sample": "sampler",
    "generate": "decoding",
    "evaluate": "eval",
    "ReleaseModel": "release",
    "ReleaseConfig": "release",
    "load_release": "release_io",
    "export_release": "export",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'bptdata.train' has no attribute {name!r}")
    value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value
