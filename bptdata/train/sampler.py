"""Generate meshes from meshes or point clouds with a trained run; every sample decodes.

An input (:mod:`bptdata.train.inputs`: a mesh, or a PLY / XYZ / NPY / NPZ / PCD point cloud)
is normalized exactly as training data was; ``num_points`` (4096) of its points condition the
model, which decodes with the grammar of :mod:`bptdata.train.decoding`. Each input's sample is
seeded by the seed and the input's identity, so it depends on nothing else in the command.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from ..codec import decode, triangles_to_mesh
from ..dataset.write import write_bytes_atomic
from ..errors import describe_os_error, named
from ..quantize import dequantize
from .checkpoint import load_checkpoint
from .decoding import Grammar, Streams, generate, row_seed  # noqa: F401
from .guard import pick_device
from .inputs import conditioning, estimate_normals, input_points, read_input  # noqa: F401
from .kinds import expect_model


def tokens_to_mesh(tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Strictly decode a stream into (vertices (V, 3) float32 in [-1, 1], faces (F, 3))."""
    v, f = triangles_to_mesh(decode(tokens))
    return dequantize(v), f


# ---------------------------------------------------------------------------- the command


def check_sampling(temperature, top_k, top_p, max_tokens, seed, batch_size) -> None:
    """Refuse a sampling option out of its range, naming it (as the CLI spells it)."""
    if temperature is not None and not (math.isfinite(temperature) and temperature >= 0):
        raise ValueError(
            f"--temperature must be a finite number >= 0 (0: greedy), not {temperature}"
        )
    if top_k is not None and (isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 0):
        raise ValueError(f"--top-k must be a whole number >= 0 (0: off), not {top_k}")
    if top_p is not None and not (math.isfinite(top_p) and 0 < top_p <= 1):
        raise ValueError(f"--top-p must be > 0 and <= 1 (1: off), not {top_p}")
    if max_tokens is not None and (not isinstance(max_tokens, int) or max_tokens < 5):
        raise ValueError(
            f"--max-tokens must be a whole number >= 5 (a face and EOS), not {max_tokens}"
        )
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ValueError(f"--seed must be a whole number from 0 to 2**63 - 1, not {seed}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"--batch-size must be a whole number >= 1, not {batch_size}")


#: what ``samples.json`` says it is: a folder holding it was written by :func:`sample`
SAMPLES_KIND = "bptdata samples"


def claim_samples_folder(out: Path) -> list[str]:
    """Check that ``out`` is new, empty or written by :func:`sample` (never mix samples into a
    folder of other files); return the sample files an earlier ``sample`` left there."""
    if not out.exists():
        return []
    if not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder; give a new --out")
    names = sorted(p.name for p in out.iterdir())
    if not names:
        return []
    try:
        have = json.loads((out / "samples.json").read_text())
        ours = isinstance(have, dict) and (
            have.get("kind") == SAMPLES_KIND or {"run", "samples"} <= set(have)
        )
    except (OSError, UnicodeDecodeError, ValueError):
        ours = False
    if not ours:
        raise ValueError(
            f"{out}: a folder that bptdata sample did not write (it holds {names[0]}"
            f"{f' and {len(names) - 1} more' if len(names) > 1 else ''}); give a new or empty --out"
        )
    return [n for n in names if n.endswith(".obj")]


def _write_mesh(v: np.ndarray, f: np.ndarray, path: Path) -> None:
    """An OBJ of (V, 3) vertices and (F, 3) faces, written atomically (no partial file)."""
    import trimesh

    text = trimesh.Trimesh(v, f, process=False).export(file_type="obj")
    write_bytes_atomic(text.encode() if isinstance(text, str) else text, path)


def sample(
    run_dir,
    inputs: Sequence[str | os.PathLike],
    out_dir,
    temperature: float | None = None,
    top_k: int | None = 50,
    top_p: float | None = 0.95,
    max_tokens: int | None = None,
    seed: int = 0,
    batch_size: int = 8,
    step: int | None = None,
    device: str | None = None,
    log: Callable[[str], None] | None = None,
    grammar: bool = True,
) -> list[dict]:
    """Generate one mesh per input with a trained run; write ``<out_dir>/<input stem>.obj``.

    Parameters
    ----------
    run_dir : path
        A run folder of :func:`bptdata.train.train` (its latest checkpoint unless ``step``), or
        a release file (``bpt-8-16-500m.pt``; sampled the authors' way: temperature 0.5, fp16
        on CUDA, fp32 on CPU, the points rounded to fp16 as they store them).
    inputs : paths
        Mesh files or point clouds (see :mod:`bptdata.train.inputs` for the formats).
    out_dir : path
        Where the OBJ files and ``samples.json`` (one entry per input) go: a new or empty
        folder, or one an earlier ``sample`` wrote.
    temperature, top_k, top_p : sampling (top-k 50, top-p 0.95 as the release; temperature
        0.7 as the paper for bptdata's model, 0.5 as the authors for theirs when None); top-k
        0 or None and top-p 1 or None turn those off.
    max_tokens : int, optional
        Longest stream (EOS included); by default the model's (``max_codes``).
    seed : int
        Seed of the point sampling and the decoding: with the input's identity (what it holds,
        see :mod:`bptdata.train.inputs`) it seeds that input's own generator, so a sample is
        the same whichever other inputs share the command, in any order or batch size.
    batch_size : int
        Inputs decoded together.
    grammar : bool
        Mask tokens that would break the stream (on by default); off reproduces the authors'
        draw, and a stream that does not decode is an input's error.

    Returns
    -------
    One dict per input: ``input``, ``output`` (path or None), ``faces``, ``tokens``, ``stop``
    (``eos``, ``max_tokens`` or ``context``), ``normals`` (``file``, ``mesh`` or ``estimated``),
    ``error``. A failing input is reported there (and on ``log``) and never stops the others.

    Raises
    ------
    ValueError
        For a sampling option out of range, or an ``out_dir`` that ``sample`` did not write.
    OSError
        When an output cannot be written (named; no partial file is left).
    """
    check_sampling(temperature, top_k, top_p, max_tokens, seed, batch_size)
    top_k = top_k or None
    top_p = top_p if top_p is not None and top_p < 1 else None
    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    out = Path(out_dir)
    earlier = claim_samples_folder(out)
    expect_model(run_dir, "sample")
    device = str(pick_device(device))  # a bad --device named before the model loads
    model, meta = load_checkpoint(run_dir, step, device)
    model.eval()
    release = meta["model"].get("kind") == "release"
    if temperature is None:
        temperature = 0.5 if release else 0.7
    cuda = torch.device(device).type == "cuda"
    if release:  # the authors' precision, encoder included (the real file's weights are bf16)
        model = model.half() if cuda else model.float()
    autocast = (
        torch.autocast(device_type="cuda", dtype=torch.bfloat16)
        if cuda and not release
        else contextlib.nullcontext()
    )
    results, ready = _read_inputs(inputs, model.config.num_points, seed, release, out, say)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise named(exc, out) from exc
    replaced = sorted({Path(r["output"]).name for r, _, _ in ready} & set(earlier))
    if replaced:
        say(
            f"note: replacing {len(replaced)} earlier sample(s) in {out}: {', '.join(replaced[:5])}"
        )
    limit = model.max_codes if max_tokens is None else min(max_tokens, model.max_codes)
    batches = [ready[b : b + batch_size] for b in range(0, len(ready), batch_size)]
    settings = {"max_tokens": max_tokens, "temperature": temperature, "top_k": top_k}
    settings.update(top_p=top_p, grammar=grammar)
    for n, group in enumerate(batches, 1):
        with _progress(limit, len(group), f"batch {n}/{len(batches)}") as bar:
            try:
                with autocast:
                    _decode(model, device, group, settings, bar, say)
            except OSError:
                raise
            except Exception as exc:  # e.g. out of memory: retry one by one
                say(f"batch of {len(group)} failed ({type(exc).__name__}: {exc}); one at a time")
                for item in group:
                    try:
                        with autocast:
                            _decode(model, device, [item], settings, None, say)
                    except OSError:
                        raise
                    except Exception as exc1:
                        item[0]["error"], item[0]["output"] = f"{type(exc1).__name__}: {exc1}", None
                        say(f"error: {item[0]['input']}: {item[0]['error']}")
    summary = {
        "kind": SAMPLES_KIND,
        "run": str(run_dir),
        "step": meta["step"],
        "grammar": grammar,
        # what --no-grammar costs: streams the strict decoder refused
        "undecodable": sum((r["error"] or "").startswith("MalformedTokens") for r in results),
        "temperature": temperature,
        "top_k": top_k,
        "top_p": top_p,
        "max_tokens": max_tokens,
        "seed": seed,
        "samples": results,
    }
    write_bytes_atomic((json.dumps(summary, indent=2) + "\n").encode(), out / "samples.json")
    return results


def _read_inputs(inputs, num_points: int, seed: int, release: bool, out: Path, say):
    """(one result dict per input, [(result, conditioning cloud, row seed)] of the usable)."""
    results: list[dict] = []
    ready: list[tuple[dict, np.ndarray, int]] = []
    names: set[str] = set()
    for path in inputs:
        res = {"input": str(path), "output": None, "faces": 0, "tokens": 0, "stop": None}
        res.update(normals=None, error=None)
        res["input_path"] = str(Path(path).resolve())  # where bptdata eval finds the reference
        results.append(res)
        name = Path(path).stem + ".obj"
        try:
            if name in names:
                raise ValueError(f"{path}: another input already writes {name}")
            names.add(name)
            inp = read_input(path, seed)
            pts = conditioning(inp, num_points, seed)
            res["normals"] = inp.normals_from
            if inp.normals_from == "estimated":
                say(f"{path}: a point cloud without normals: normals estimated, facing outward")
            if release:  # the authors store their 50k points as fp16
                pts = pts.astype(np.float16).astype(np.float32)
            res["output"] = str(out / name)
            ready.append((res, pts, row_seed(seed, inp.identity)))
        except OSError as exc:
            res["error"] = describe_os_error(exc) if exc.errno is not None else str(exc)
            say(f"error: {res['error']}")
        except Exception as exc:  # one bad input never stops the others
            res["error"] = f"{type(exc).__name__}: {exc}"
            say(f"error: {res['error']}")
    return results, ready


def _decode(model, device, group, settings: dict, bar, say) -> None:
    """Sample a batch of ready inputs and write each sample's OBJ."""
    dtype = next(model.parameters()).dtype
    pts = torch.from_numpy(np.stack([p for _, p, _ in group])).to(device, dtype)
    streams = generate(
        model,
        pts,
        settings["max_tokens"],
        temperature=settings["temperature"],
        top_k=settings["top_k"],
        top_p=settings["top_p"],
        seed=[s for _, _, s in group],
        grammar=settings["grammar"],
        progress=None if bar is None else bar.update_to,
    )
    for (res, _, _), tokens, stop in zip(group, streams, streams.stops):
        res["stop"], res["tokens"] = stop, int(len(tokens))
        try:
            v, f = tokens_to_mesh(tokens)
            _write_mesh(v, f, Path(res["output"]))
            res["faces"] = int(len(f))
            say(f"{res['input']} -> {res['output']}: {len(f)} faces, {len(tokens)} tokens ({stop})")
        except OSError:  # a full or read-only disk stops the run: every write fails
            raise
        except Exception as exc:
            res["error"], res["output"] = f"{type(exc).__name__}: {exc}", None
            say(f"error: {res['input']}: {res['error']}")


@contextlib.contextmanager
def _progress(total: int, rows: int, desc: str):
    """A progress bar on stderr (where it is a terminal) of one batch: tokens, rows done."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="tok", leave=False, disable=None, file=sys.stderr)

    def update_to(tokens: int, done: int) -> None:
        bar.update(tokens - bar.n)
        bar.set_postfix_str(f"{done}/{rows} samples done", refresh=False)

    bar.update_to = update_to
    try:
        yield bar
    finally:
        bar.close()
