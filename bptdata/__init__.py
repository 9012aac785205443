"""bptdata: folders of 3D assets to BPT training data, and the model that reads it.

The codec and the preprocessing are plain functions over numpy arrays::

    from bptdata import load_mesh, preprocess, encode, decode
    raw = load_mesh("chair.glb")
    q = preprocess(raw.vertices, raw.faces)      # 7-bit vertices, reference order
    tokens = encode(q.vertices, q.faces)          # the released checkpoint's stream
    triangles = decode(tokens)                    # (F, 3, 3) quantized corners

``import bptdata`` itself imports nothing heavy and changes nothing in the process: each name
below is imported from its module when first used.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("bptdata")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+source"

#: public name -> the module that defines it
_EXPORTS = {
    "Decoded": "codec",
    "MalformedTokens": "codec",
    "decode": "codec",
    "decode_lenient": "codec",
    "encode": "codec",
    "LoadError": "io.load",
    "RawMesh": "io.load",
    "load_mesh": "io.load",
    "Quantized": "quantize",
    "dequantize": "quantize",
    "preprocess": "quantize",
    "load_release": "train.release_io",  # imports torch when first used (the train extra)
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'bptdata' has no attribute {name!r}")
    value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
