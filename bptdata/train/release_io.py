"""Read the authors' released checkpoint safely (writing one back: :mod:`bptdata.train.export`).

The real ``bpt-8-16-500m.pt`` pickles DeepSpeed training state beside the weights, so
``torch.load(weights_only=True)`` refuses it and ``weights_only=False`` would run whatever a
download pickled. :func:`read_release` keeps torch's restricted unpickler and gives the three
DeepSpeed classes inert stand-ins (they are built, keep nothing and import nothing); any other
class is refused with its name. Only the tensors are kept.
"""

from __future__ import annotations

import pickle
import re
import sys
from collections.abc import Callable
from pathlib import Path

import torch

from .release import ENC_QUERY, ReleaseConfig, ReleaseModel

#: the classes the authors' file pickles beside the weights (DeepSpeed's training state)
DEEPSPEED_GLOBALS = (
    "deepspeed.runtime.fp16.loss_scaler.LossScaler",
    "deepspeed.runtime.zero.config.ZeroStageEnum",
    "deepspeed.utils.tensor_fragment.fragment_address",
)


class ReleaseFileError(ValueError):
    """A file that is not a release checkpoint bptdata loads (the message names the file)."""


class _Inert:
    """Takes whatever the unpickler hands it and keeps none of it."""

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass


def _stand_ins() -> list[type]:
    """Classes named as the DeepSpeed globals (module and qualname), so the restricted
    unpickler finds them without importing anything."""
    out = []
    for full in DEEPSPEED_GLOBALS:
        module, _, name = full.rpartition(".")
        out.append(type(name, (_Inert,), {"__module__": module, "__qualname__": name}))
    return out


def read_release(path, device="cpu") -> tuple[dict[str, torch.Tensor], dict | None]:
    """The state_dict of a release checkpoint, and its ``config`` dict if it has one.

    Parameters
    ----------
    path : path-like
        A file with a ``model`` key (the authors' layout, or :func:`~bptdata.train.export.export_release`'s) or a
        bare state_dict.
    device : str
        Where the tensors are mapped.

    Raises
    ------
    ReleaseFileError
        When the file pickles any class but tensors, plain containers and the DeepSpeed
        globals (named in the message), or holds no state_dict.
    """
    path = Path(path)
    try:
        with torch.serialization.safe_globals(_stand_ins()):
            obj = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        what = f"the class {found.group(1)}" if found else "an object it may not build"
        raise ReleaseFileError(
            f"{path}: refused: it pickles {what}; bptdata loads only tensors, plain containers "
            "and the authors' DeepSpeed state (inert)"
        ) from None
    except (RuntimeError, OSError, EOFError) as exc:
        raise ReleaseFileError(f"{path}: not a torch checkpoint ({exc})") from None
    config = None
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        config = obj.get("config") if isinstance(obj.get("config"), dict) else None
        obj = obj["model"]
    if (
        not isinstance(obj, dict)
        or not obj
        or not all(isinstance(v, torch.Tensor) for v in obj.values())
    ):
        raise ReleaseFileError(f"{path}: neither a 'model' state_dict nor a bare state_dict")
    return dict(obj), config


def check_state_dict(model: torch.nn.Module, sd: dict, where: str) -> None:
    """Raise :class:`ReleaseFileError` unless ``sd`` has exactly ``model``'s keys and shapes."""
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = sorted(set(want) - set(sd))
    extra = sorted(set(sd) - set(want))
    shapes = [
        f"{k} {tuple(sd[k].shape)} != {want[k]}"
        for k in want
        if k in sd and tuple(sd[k].shape) != want[k]
    ]
    problems = []
    for label, items in (("missing", missing), ("unexpected", extra), ("wrong shape", shapes)):
        if items:
            more = f" (+{len(items) - 3} more)" if len(items) > 3 else ""
            problems.append(f"{len(items)} {label}: {', '.join(items[:3])}{more}")
    if problems:
        raise ReleaseFileError(f"{where}: not the release architecture: {'; '.join(problems)}")


def release_config(
    sd: dict, config: dict | None = None, enc_heads: int | None = None, where: str = "", **extra
) -> ReleaseConfig:
    """The sizes of a release state_dict. The encoder's heads are in no shape: ``enc_heads``,
    else the file's ``config``, else 64-wide heads (the released encoder: 768 / 12)."""
    heads = enc_heads or (config or {}).get("enc_heads")
    width = sd.get(ENC_QUERY, torch.empty(0, 0)).shape[-1]
    if heads is None and width % 64:
        raise ReleaseFileError(
            f"{where}: the encoder's width {width} is no multiple of 64 and the file names no "
            "enc_heads: pass enc_heads"
        )
    return ReleaseConfig.from_state_dict(sd, enc_heads=heads or width // 64, **extra)


def load_release(
    path,
    device="cpu",
    dtype: torch.dtype | None = None,
    enc_heads: int | None = None,
    log: Callable[[str], None] | None = None,
) -> ReleaseModel:
    """The authors' released model (or a toy of the same architecture) from ``path``, in eval
    mode; the sizes come from the tensors' shapes, every key and shape is checked strictly.

    Parameters
    ----------
    path : path-like
        ``bpt-8-16-500m.pt`` (Hugging Face ``whaohan/bpt``), or a file :func:`~bptdata.train.export.export_release`
        wrote; never unpickled beyond tensors (see :func:`read_release`).
    device : str or torch.device
    dtype : torch.dtype, optional
        Cast the weights (the real file's are bf16); None keeps the file's.
    enc_heads : int, optional
        The encoder's heads, for a file whose encoder width is no multiple of 64 and that has
        no ``config`` (the real file needs none: 12).
    log : callable, optional
        Gets the one line saying what was loaded (stderr by default).

    Raises
    ------
    ReleaseFileError
        When the file is refused, or its keys or shapes are not the release architecture's.
    """
    sd, config = read_release(path)
    cfg = release_config(sd, config, enc_heads, str(path))
    with torch.device("meta"):  # no memory until the file's tensors are assigned
        model = ReleaseModel(cfg)
    check_state_dict(model, sd, str(path))
    model.load_state_dict(sd, strict=True, assign=True)  # keeps the frozen parts frozen
    model = model.to(device=device, dtype=dtype).eval()
    dt = str(dtype or next(iter(sd.values())).dtype).replace("torch.", "")
    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    say(
        f"loaded {path}: release model, {model.num_params() / 1e6:.1f}M parameters "
        f"({cfg.depth} x {cfg.dim} decoder, {cfg.enc_layers} x {cfg.enc_width} encoder), {dt}"
    )
    return model
