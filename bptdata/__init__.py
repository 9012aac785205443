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
# a Ctrl-C while they ran was lost and left a part of trimesh broken: while they run, SIGINT
# only records itself (Python runs signal handlers in the main thread, whichever thread the
# signal reached), and once they are done the handler there was before gets it (called, not
# signalled again: a wakeup fd, asyncio's, saw the signal once already)
_sigint: list = []
_HOLD = _threading.current_thread() is _threading.main_thread()
_previous = _signal.signal(_signal.SIGINT, lambda *a: _sigint.append(a[1])) if _HOLD else None
try:
    from .codec import Decoded, MalformedTokens, decode, decode_lenient, encode
    from .load import LoadError, RawMesh, load_mesh
    from .quantize import Quantized, dequantize, preprocess
finally:
    if _HOLD:
        _signal.signal(_signal.SIGINT, _signal.SIG_DFL if _previous is None else _previous)
        if _sigint:
            if callable(_previous):  # Python's default raises KeyboardInterrupt here
                _previous(_signal.SIGINT, _sigint[0])
            elif _previous in (_signal.SIG_DFL, None):
                _signal.raise_signal(_signal.SIGINT)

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
