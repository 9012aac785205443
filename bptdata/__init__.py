"""bptdata: folders of 3D assets to BPT training data, and the model that reads it.

The codec and the preprocessing are plain functions over numpy arrays::

    from bptdata import load_mesh, preprocess, encode, decode
    raw = load_mesh("chair.glb")
    q = preprocess(raw.vertices, raw.faces)      # 7-bit vertices, reference order
    tokens = encode(q.vertices, q.faces)          # the released checkpoint's stream
    triangles = decode(tokens)                    # (F, 3, 3) quantized corners
"""

import signal as _signal
import threading as _threading
from importlib.metadata import PackageNotFoundError, version

# trimesh's imports catch BaseException (an optional part that fails becomes a placeholder), so
# a Ctrl-C while they run was lost and left trimesh.path broken: SIGINT is held until they are
# done, then delivered (a KeyboardInterrupt here, at the end of the import)
_HOLD = (
    hasattr(_signal, "pthread_sigmask") and _threading.current_thread() is _threading.main_thread()
)
_mask = _signal.pthread_sigmask(_signal.SIG_BLOCK, {_signal.SIGINT}) if _HOLD else None
try:
    from .codec import Decoded, MalformedTokens, decode, decode_lenient, encode
    from .load import LoadError, RawMesh, load_mesh
    from .quantize import Quantized, dequantize, preprocess
finally:
    if _HOLD:
        _signal.pthread_sigmask(_signal.SIG_SETMASK, _mask)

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
