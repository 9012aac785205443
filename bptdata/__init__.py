"""bptdata: folders of 3D assets to BPT training data, and the model that reads it.

The codec and the preprocessing are plain functions over numpy arrays::

    from bptdata import load_mesh, preprocess, encode, decode
    raw = load_mesh("chair.glb")
    q = preprocess(raw.vertices, raw.faces)      # 7-bit vertices, reference order
    tokens = encode(q.vertices, q.faces)          # the released checkpoint's stream
    triangles = decode(tokens)                    # (F, 3, 3) quantized corners
"""

from importlib.metadata import PackageNotFoundError, version

from .codec import Decoded, MalformedTokens, decode, decode_lenient, encode
from .load import LoadError, RawMesh, load_mesh
from .quantize import Quantized, dequantize, preprocess

try:
    __version__ = version("bptdata")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+source"

__all__ = [
    "Decoded",
    "LoadError",
    "MalformedTokens",
    "Quantized",
    "RawMesh",
    "__version__",
    "decode",
    "decode_lenient",
    "dequantize",
    "encode",
    "load_mesh",
    "preprocess",
]
