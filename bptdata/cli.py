"""The ``bptdata`` command line: a thin layer over the package's functions."""

from __future__ import annotations

import sys

import click
import numpy as np

from . import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="bptdata")
def main():
    """Turn folders of 3D assets into BPT training data, and train and sample the model.

    \b
    Typical run:
      bptdata ingest assets/ --out data/meshes
      bptdata tokenize data/meshes --out data/train --max-len 9600
      bptdata stats data/train --report report/
      bptdata train data/train --out runs/tiny
    """


@main.command()
@click.argument("files", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--tokens",
    "tokens_out",
    type=click.Path(dir_okay=False),
    help="Write the tokens as .npy (int32); with several FILES, FILE stem is appended.",
)
def encode(files, tokens_out):
    """Encode mesh FILES with the reference preprocessing and BPT; print their sizes.

    \b
    Prints, per file: faces, vertices, tokens and the ratio tokens / (9 x faces).
    Example:
      bptdata encode chair.glb --tokens chair.npy
    """
    from .codec import encode as bpt_encode
    from .load import LoadError, load_mesh
    from .quantize import preprocess

    failed = 0
    click.echo(f"{'file':<48} {'faces':>8} {'verts':>8} {'tokens':>8} {'ratio':>7}")
    for path in files:
        try:
            raw = load_mesh(path)
        except LoadError as exc:
            click.echo(f"error: {exc}", err=True)
            failed += 1
            continue
        q = preprocess(raw.vertices, raw.faces)
        if len(q.faces) == 0:
            click.echo(f"error: {path}: every face collapsed under quantization", err=True)
            failed += 1
            continue
        tokens = bpt_encode(q.vertices, q.faces)
        ratio = len(tokens) / (9 * len(q.faces))
        click.echo(
            f"{path:<48} {len(q.faces):>8} {len(q.vertices):>8} {len(tokens):>8} {ratio:>7.3f}"
        )
        if tokens_out:
            out = tokens_out
            if len(files) > 1:
                from pathlib import Path

                p = Path(tokens_out)
                out = str(p.with_name(f"{p.stem}-{Path(path).stem}{p.suffix or '.npy'}"))
            np.save(out, tokens)
    sys.exit(1 if failed else 0)


@main.command()
@click.argument("tokens", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--out",
    required=True,
    type=click.Path(dir_okay=False),
    help="Mesh file to write (.obj, .ply, .glb, ...).",
)
@click.option(
    "--lenient", is_flag=True, help="Skip malformed parts of the stream instead of failing."
)
def decode(tokens, out, lenient):
    """Decode a BPT token file (.npy) into a mesh in the normalized cube [-1, 1].

    \b
    Example:
      bptdata decode chair.npy --out chair.obj
    """
    import trimesh

    from .codec import MalformedTokens, decode_lenient, triangles_to_mesh
    from .codec import decode as bpt_decode
    from .quantize import dequantize

    try:
        t = np.load(tokens, allow_pickle=False)
    except Exception as exc:
        raise click.ClickException(f"{tokens}: not a numpy token file ({exc})") from exc
    try:
        if lenient:
            res = decode_lenient(t)
            tri = res.triangles
            if res.skipped:
                click.echo(f"{tokens}: skipped {res.skipped} malformed part(s)", err=True)
        else:
            tri = bpt_decode(t)
    except MalformedTokens as exc:
        raise click.ClickException(f"{tokens}: {exc}; --lenient decodes what it can") from exc
    v, f = triangles_to_mesh(tri)
    trimesh.Trimesh(dequantize(v), f, process=False).export(out)
    click.echo(f"{out}: {len(f)} faces, {len(v)} vertices")


if __name__ == "__main__":
    main()
