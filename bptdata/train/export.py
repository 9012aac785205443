"""Write a release-architecture bptdata run back as the authors' checkpoint file."""

from __future__ import annotations

import errno
from pathlib import Path

import torch

from ..config_table import from_table
from ..errors import named
from .checkpoint import read_checkpoint, save_atomic
from .kinds import expect_model
from .model import EOS
from .release import NUM_LOGITS, PAD_CODE, ReleaseConfig, ReleaseModel
from .release_io import check_state_dict


def authors_config(cfg: ReleaseConfig) -> dict:
    """``config`` of an exported file, with the names the authors' files use."""
    return {
        "dim": cfg.dim,
        "attn_depth": cfg.depth,
        "attn_heads": cfg.heads,
        "attn_dim_head": cfg.dim_head,
        "max_seq_len": cfg.max_seq_len,
        "enc_width": cfg.enc_width,
        "enc_heads": cfg.enc_heads,
        "enc_latents": cfg.enc_latents,
        "enc_layers": cfg.enc_layers,
        "enc_decoder_layers": cfg.enc_decoder_layers,
        "enc_embed_dim": cfg.enc_embed_dim,
        "cond_dim_out": cfg.cond_dim,
        "num_freqs": cfg.num_freqs,
        "vocab": NUM_LOGITS - 1,
        "eos": EOS,
        "pad": PAD_CODE,
        "logits": NUM_LOGITS,
        "qk_norm_scale": 10.0,
        "cross_mem_kv": cfg.mem_kv,
    }


def export_release(run_dir, out, step: int | None = None, dtype: torch.dtype | None = None) -> Path:
    """Write a release-architecture run's checkpoint as the authors' file: ``{'model':
    state_dict, 'config': sizes}``, every key at full size (the unused encoder parts too),
    nothing pickled but tensors and plain containers.

    Parameters
    ----------
    run_dir : path
        A bptdata run trained with ``--config release`` (its latest checkpoint unless ``step``).
    out : path
        The file to write (replaced atomically).
    dtype : torch.dtype, optional
        Cast the weights (e.g. ``torch.bfloat16`` as the release ships); None keeps fp32.

    Raises
    ------
    ValueError
        When the run is not of the release architecture.
    OSError
        When the file cannot be written (named; no temporary file is left).
    """
    expect_model(run_dir, "export")
    ck = read_checkpoint(run_dir, step)
    if ck.meta["model"].get("kind") != "release":
        raise ValueError(
            f"{run_dir}: a bptdata-architecture run; only runs trained with --config release "
            "(or --init of a release file) export to the release format"
        )
    cfg = from_table(ReleaseConfig, ck.meta["model"], str(run_dir), "model")
    with torch.device("meta"):
        ref = ReleaseModel(cfg)
    check_state_dict(ref, ck.weights, str(run_dir))
    sd = {k: v.detach().to(dtype or v.dtype).contiguous().cpu() for k, v in ck.weights.items()}
    out = Path(out)
    if out.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder", str(out))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise named(exc, out.parent) from exc
    save_atomic({"model": sd, "config": authors_config(cfg)}, out)
    return out
