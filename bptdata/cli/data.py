"""The data commands: encode, decode, ingest, tokenize, stats and demo."""

from __future__ import annotations

import sys

import click
import numpy as np

from .runner import resumable


def engine_options(fn):
    """``--engine`` and ``--address``, shared by the stages that run units (bptdata.run.engine)."""
    fn = click.option(
        "--address",
        default=None,
        help="Ray cluster address, e.g. auto or HOST:6379 (with --engine ray; none: a local Ray).",
    )(fn)
    return click.option(
        "--engine",
        type=click.Choice(["local", "ray"]),
        default="local",
        show_default=True,
        help="local: a process pool on this machine; ray: Ray tasks (the bptdata[ray] extra).",
    )(fn)


@click.command()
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
    from ..codec import encode as bpt_encode
    from ..io.load import LoadError, load_mesh
    from ..quantize import preprocess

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


@click.command()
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

    from ..codec import MalformedTokens, decode_lenient, triangles_to_mesh
    from ..codec import decode as bpt_decode
    from ..quantize import dequantize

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


@click.command()
@click.argument("meshes_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Training dataset.")
@click.option(
    "--max-len",
    default=9600,
    show_default=True,
    type=click.IntRange(min=0),
    help="Reject sequences longer than this as too_long; 0 keeps every length.",
)
@click.option(
    "--points",
    "num_points",
    default=50_000,
    show_default=True,
    type=click.IntRange(min=1),
    help="Surface points (with normals) stored per mesh.",
)
@click.option(
    "--workers",
    default=1,
    show_default=True,
    type=click.IntRange(min=1),
    help="Processes tokenizing units in parallel (same shards for any number).",
)
@engine_options
@click.option(
    "--shard-rows",
    default=128,
    show_default=True,
    type=click.IntRange(min=1),
    help="Input meshes per unit, hence the most rows in one training shard.",
)
@click.option("--seed", default=0, show_default=True, help="Mixed into every uid's point seed.")
def tokenize(meshes_dir, out, max_len, num_points, workers, engine, address, shard_rows, seed):
    """Tokenize a meshes dataset (bptdata ingest) into a training dataset.

    \b
    For each mesh: BPT tokens (rejected as too_long beyond --max-len), then --points
    area-weighted surface points with normals, seeded by the mesh uid. Re-run the same
    command to resume a killed run; the shards are the same for any --workers.
    Example:
      bptdata tokenize data/meshes --out data/train --max-len 9600 --workers 4
    """
    from ..dataset import DatasetError
    from ..run.engine import EngineError
    from ..tokenize import TokenizeError, summary, tokenize_dataset

    with resumable("tokenize"):
        try:
            manifest = tokenize_dataset(
                meshes_dir,
                out,
                max_len=max_len,
                num_points=num_points,
                workers=workers,
                engine=engine,
                address=address,
                shard_rows=shard_rows,
                seed=seed,
            )
        except (DatasetError, TokenizeError, EngineError) as exc:
            raise click.ClickException(str(exc)) from exc
    click.echo(summary(manifest))


@click.command()
@click.argument("sources", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset folder.")
@click.option(
    "--pipeline",
    default="default",
    show_default=True,
    help="Preset name in pipelines/ (default, reference) or a path to a TOML file.",
)
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1), help="Workers.")
@click.option(
    "--overrides",
    type=click.Path(exists=True, dir_okay=False),
    help="A curator's decisions (bptdata review's DATASET/review.jsonl): rejected files are "
    "rejected as reviewed_reject, kept ones kept despite a filter; matched by file sha256.",
)
@engine_options
def ingest(sources, out, pipeline, workers, overrides, engine, address):
    """Walk SOURCES and write a curated, de-duplicated meshes dataset to --out.

    \b
    Every file ends up kept (a Parquet row) or rejected with a reason (rejects/);
    re-running the same command resumes. Prints a summary table of the outcomes.
    Example:
      bptdata ingest assets/ more-assets/ --out data/meshes --workers 4
      bptdata ingest assets/ --out data/meshes-ref --pipeline reference
      bptdata ingest assets/ --out data/meshes-2 --overrides data/meshes/review.jsonl
    """
    from ..dataset import DatasetError
    from ..dataset.write import arrow_without_pandas
    from ..ingest.config import PipelineError
    from ..ingest.stage import ingest as run_ingest
    from ..ingest.stage import summary_table
    from ..run.engine import EngineError

    arrow_without_pandas()  # this process is the command's: no pandas needed
    with resumable("ingest"):
        try:
            if overrides:  # the file's decisions now: the run applies what it holds at start
                from ..ingest.config import load_pipeline
                from ..ingest.overrides import with_overrides

                pipeline = with_overrides(load_pipeline(pipeline), overrides)
            manifest = run_ingest(list(sources), out, pipeline, workers, engine, address)
        except (PipelineError, DatasetError, FileNotFoundError, EngineError) as exc:
            raise click.ClickException(str(exc)) from exc
    click.echo(summary_table(manifest))
    n = len(manifest["shards"])
    click.echo(f"wrote {out} ({n} shard{'' if n == 1 else 's'})")
    if manifest["counts"]["discovered"] == 0:
        click.echo(f"warning: no files under {', '.join(sources)}", err=True)


@click.command()
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON.")
@click.option(
    "--report",
    "report_dir",
    type=click.Path(file_okay=False),
    help="Write an HTML report (plots, mesh thumbnails) to this folder: REPORT/index.html.",
)
@click.option(
    "--no-compare",
    is_flag=True,
    help="Skip the tokenizer comparison and AVD@t (the slow part on big datasets).",
)
@click.option("--limit", type=int, help="Read only the first LIMIT kept meshes.")
@click.option("--samples", default=24, show_default=True, help="Kept meshes shown as thumbnails.")
@click.option("--seed", default=0, show_default=True, help="Seed of the sampled meshes.")
@click.option(
    "--workers",
    default=1,
    show_default=True,
    type=click.IntRange(1),
    help="Processes reading shards in parallel (same result for any number).",
)
@click.option(
    "--no-verify",
    is_flag=True,
    help="Skip checking the shards against the sha256 the manifest records.",
)
def stats(dataset, as_json, report_dir, no_compare, limit, samples, seed, workers, no_verify):
    """Statistics of a meshes or training DATASET: outcomes, sizes, compression, AVD@t.

    \b
    Streams the shards (memory bounded whatever the size) and prints counts per outcome and
    reject reason, face/vertex/token distributions, the share within 4k/8k/9600/16k tokens,
    the compression ratio, a tokenizer comparison (vanilla, block-only, AMT, BPT) and AVD@t.
    Examples:
      bptdata stats data/train
      bptdata stats data/meshes --json > stats.json
      bptdata stats data/train --report report/    # then open report/index.html
    """
    from ..dataset import DatasetError
    from ..stats import compute_stats, render_terminal, to_json

    if report_dir:
        from ..stats.report import check_report_folder

        try:
            check_report_folder(report_dir)  # before the statistics, which may take long
        except ValueError as exc:
            raise click.ClickException(str(exc)) from exc
    try:
        result = compute_stats(
            dataset,
            compare=not no_compare,
            limit=limit,
            samples=samples,
            seed=seed,
            workers=workers,
            verify=not no_verify,
        )
    except DatasetError as exc:
        raise click.ClickException(str(exc)) from exc
    index = None
    if report_dir:
        from ..stats.report import write_report

        index = write_report(result, report_dir)
    click.echo(to_json(result) if as_json else render_terminal(result), nl=not as_json)
    if index is not None:
        click.echo(f"report: {index}", err=True)


@click.command()
@click.option(
    "--out",
    default="demo-out",
    show_default=True,
    type=click.Path(file_okay=False),
    help="Output folder: new, empty, or an earlier demo's (replaced).",
)
@click.option("--seed", default=0, show_default=True, help="Seed of the generated corpus.")
@click.option("--workers", type=click.IntRange(min=1), help="Ingest/tokenize workers [all CPUs].")
@engine_options
@click.option(
    "--steps", default=60, show_default=True, type=click.IntRange(min=1), help="Training steps."
)
@click.option(
    "--points",
    "num_points",
    default=50_000,
    show_default=True,
    type=click.IntRange(min=1),
    help="Surface points stored per training mesh.",
)
def demo(out, seed, workers, engine, address, steps, num_points):
    """Generate a small corpus and run the whole chain on it, in a few minutes on a CPU.

    \b
    Writes OUT/corpus (artist-like assets, scan-like meshes, broken files), then runs ingest,
    stats with HTML reports, tokenize, a short training run of the tiny model, sampling and
    eval, and prints where each output went.
    Example:
      bptdata demo --out demo-out        # what `make demo` runs
    """
    from ..demo import run_demo

    try:
        results = run_demo(
            out,
            seed=seed,
            workers=workers,
            engine=engine,
            address=address,
            train_steps=steps,
            num_points=num_points,
            log=lambda s: click.echo(s, err=True),
        )
    except FileExistsError as exc:
        raise click.ClickException(str(exc)) from exc
    from ..demo import render_results

    click.echo(render_results(results))
