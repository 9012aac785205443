"""The ``bptdata`` command line: a thin layer over the package's functions."""

from __future__ import annotations

import sys

import click
import numpy as np

from . import __version__
from .runner import DEBUG_ENV, OneLineErrors, held_sigint, resumable


@click.group(cls=OneLineErrors, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="bptdata")
@click.option(
    "--debug",
    is_flag=True,
    help=f"Show the traceback of a failure (as {DEBUG_ENV}=1 does), not just its one line.",
)
def main(debug):
    """Turn folders of 3D assets into BPT training data, and train and sample the model.

    \b
    Typical run:
      bptdata ingest assets/ --out data/meshes
      bptdata tokenize data/meshes --out data/train --max-len 1022
      bptdata stats data/train --report report/
      bptdata train data/train --out runs/tiny --config tiny
    """
    if debug:
        import os

        os.environ[DEBUG_ENV] = "1"


def run() -> None:
    """The ``bptdata`` console script: import trimesh with Ctrl-C held, then run the command."""
    with held_sigint():
        import trimesh  # noqa: F401  (imported once here; the commands find it loaded)
    main()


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
    from .io.load import LoadError, load_mesh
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


@main.command()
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
    from .dataset import DatasetError
    from .run.engine import EngineError
    from .tokenize import TokenizeError, summary, tokenize_dataset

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


@main.command()
@click.argument("sources", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset folder.")
@click.option(
    "--pipeline",
    default="default",
    show_default=True,
    help="Preset name in pipelines/ (default, reference) or a path to a TOML file.",
)
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1), help="Workers.")
@engine_options
def ingest(sources, out, pipeline, workers, engine, address):
    """Walk SOURCES and write a curated, de-duplicated meshes dataset to --out.

    \b
    Every file ends up kept (a Parquet row) or rejected with a reason (rejects.parquet);
    re-running the same command resumes. Prints a summary table of the outcomes.
    Example:
      bptdata ingest assets/ more-assets/ --out data/meshes --workers 4
      bptdata ingest assets/ --out data/meshes-ref --pipeline reference
    """
    from .dataset import DatasetError
    from .ingest.config import PipelineError
    from .ingest.stage import ingest as run_ingest
    from .ingest.stage import summary_table
    from .run.engine import EngineError
    from .units import arrow_without_pandas

    arrow_without_pandas()  # this process is the command's: no pandas needed
    with resumable("ingest"):
        try:
            manifest = run_ingest(list(sources), out, pipeline, workers, engine, address)
        except (PipelineError, DatasetError, FileNotFoundError, EngineError) as exc:
            raise click.ClickException(str(exc)) from exc
    click.echo(summary_table(manifest))
    n = len(manifest["shards"])
    click.echo(f"wrote {out} ({n} shard{'' if n == 1 else 's'})")
    if manifest["counts"]["discovered"] == 0:
        click.echo(f"warning: no files under {', '.join(sources)}", err=True)


@main.command()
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
    from .dataset import DatasetError
    from .stats import compute_stats, render_terminal, to_json

    if report_dir:
        from .stats.report import check_report_folder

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
        from .stats.report import write_report

        index = write_report(result, report_dir)
    click.echo(to_json(result) if as_json else render_terminal(result), nl=not as_json)
    if index is not None:
        click.echo(f"report: {index}", err=True)


@main.command()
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
    from .demo import run_demo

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
    from .demo import render_results

    click.echo(render_results(results))


@main.command()
@click.argument("data", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Run folder.")
@click.option(
    "--config",
    "config",
    default="tiny",
    show_default=True,
    help="A bundled config (tiny, paper, release) or a TOML file that names one as its base "
    '(base = "tiny") and overrides some fields.',
)
@click.option("--max-steps", type=int, help="Optimizer steps (overrides the config).")
@click.option("--resume", is_flag=True, help="Continue from the run folder's latest checkpoint.")
@click.option("--device", help="Torch device (default: the local GPU, else cpu).")
@click.option(
    "--init",
    type=click.Path(exists=True),
    help="Start from these weights: a run folder, or a release file (with --config release).",
)
def train(data, out, config, max_steps, resume, device, init):
    """Train the point-cloud-conditioned BPT model on a training dataset DATA.

    \b
    Writes model_<step>.pt + meta_<step>.json checkpoints and log.jsonl to --out.
    Examples:
      bptdata train data/train --out runs/tiny --config tiny --max-steps 500
      bptdata train data/train --out runs/tiny --resume
      bptdata train data/train --out runs/ft --config release --init bpt-8-16-500m.pt
      torchrun --nproc-per-node 8 -m bptdata.cli train data/train --out runs/paper --config paper
    """
    import os

    from .dataset import DatasetError
    from .train.loop import train as run_train

    hint = "run the same command with --resume to continue from the checkpoint"
    with resumable("train", hint):
        try:
            r = run_train(
                data, out, config=config, max_steps=max_steps, resume=resume, device=device,
                init=init,
            )  # fmt: skip
        except (FileNotFoundError, ValueError, DatasetError) as exc:
            raise click.ClickException(str(exc)) from exc
    if os.environ.get("RANK", "0") != "0":
        return  # under torchrun, rank 0 reports
    val = f", val loss {r['val_loss']:.4f}" if r["val_loss"] is not None else ""
    last = f", loss {r['losses'][-1]:.4f}" if r["losses"] else ""
    click.echo(f"step {r['step']}{last}{val}; checkpoint {r['checkpoint']}")


@main.command()
@click.argument("run", type=click.Path(exists=True))
@click.option(
    "--input",
    "inputs",
    multiple=True,
    required=True,
    type=click.Path(exists=True, dir_okay=False),
    help="Mesh file or .npy point cloud ((N, 3) or (N, 6)); repeat for several.",
)
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option(
    "--temperature", type=float, help="0 decodes greedily [default: 0.7; 0.5 for a release file]."
)
@click.option("--top-k", default=50, show_default=True, help="0 turns it off.")
@click.option("--top-p", default=0.95, show_default=True, help="1 turns it off.")
@click.option("--max-tokens", type=int, help="Longest stream (default: the model's context).")
@click.option("--seed", default=0, show_default=True, help="Seed of the point draw and decoding.")
@click.option("--step", type=int, help="Checkpoint step (default: the latest).")
@click.option("--device", help="Torch device (default: cuda if present, else cpu).")
@click.option("--no-grammar", is_flag=True, help="Draw as the authors do: no grammar mask.")
def sample(run, inputs, out, temperature, top_k, top_p, max_tokens, seed, step, device,
           no_grammar):  # fmt: skip
    """Generate a mesh per --input with the model of RUN; write OUT/<input name>.obj.

    \b
    RUN is a run folder or the authors' released file (bpt-8-16-500m.pt).
    Every sample decodes: the sampler masks tokens that would break the stream
    (--no-grammar turns it off and counts the samples that do not decode).
    Examples:
      bptdata sample runs/tiny --input chair.glb --input scan.npy --out samples/
      bptdata sample bpt-8-16-500m.pt --input chair.glb --out samples/ --seed 1
    """
    from .train.sampler import sample as run_sample

    try:
        rows = run_sample(
            run,
            list(inputs),
            out,
            temperature=temperature,
            top_k=top_k or None,
            top_p=top_p if 0 < top_p < 1 else None,
            max_tokens=max_tokens,
            seed=seed,
            step=step,
            device=device,
            grammar=not no_grammar,
        )
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    failed = sum(r["error"] is not None for r in rows)
    click.echo(f"{len(rows) - failed} of {len(rows)} inputs sampled into {out}")
    if no_grammar:
        bad = sum((r["error"] or "").startswith("MalformedTokens") for r in rows)
        click.echo(f"{bad} of {len(rows)} unconstrained samples did not decode")
    sys.exit(1 if failed else 0)


@main.command()
@click.argument("run", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--format", "fmt", type=click.Choice(["release"]), required=True, help="Target layout."
)
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="File to write.")
@click.option("--step", type=int, help="Checkpoint step (default: the latest).")
@click.option("--bf16", is_flag=True, help="Cast the weights to bf16, as the release ships.")
def export(run, fmt, out, step, bf16):
    """Write the model of RUN as a file the authors' loader accepts strictly.

    \b
    RUN must be of the release architecture (trained with --config release).
    Example:
      bptdata export runs/ft --format release --out model.pt
    """
    import torch

    from .train.release_io import export_release

    try:
        path = export_release(run, out, step, torch.bfloat16 if bf16 else None)
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {path} ({fmt} format)")


@main.command("eval")
@click.argument("generated_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("reference_dir", required=False, type=click.Path(exists=True, file_okay=False))
@click.option("--num-points", default=1024, show_default=True, help="Points per surface.")
@click.option("--seed", default=0, show_default=True, help="Seed of the surface point sampling.")
@click.option("--json", "as_json", type=click.Path(dir_okay=False), help="Also write results.")
def eval_cmd(generated_dir, reference_dir, num_points, seed, as_json):
    """Chamfer and Hausdorff distance of GENERATED_DIR/*.obj to their references.

    \b
    A reference is the same-named mesh in REFERENCE_DIR or anywhere in its tree, else the
    input samples.json records for the sample (so `bptdata eval samples/` needs no copies).
    Both meshes are normalized as training data is; distances in that [-1, 1] frame.
    Examples:
      bptdata eval samples/
      bptdata eval samples/ references/ --json eval.json
    """
    import json

    from .train.eval import evaluate

    res = evaluate(generated_dir, reference_dir, num_points=num_points, seed=seed)
    click.echo(f"{'name':<40} {'chamfer':>9} {'hausdorff':>9}")
    for r in res["rows"]:
        if r["error"]:
            click.echo(f"{r['name']:<40} error: {r['error']}")
        else:
            click.echo(f"{r['name']:<40} {r['chamfer']:>9.4f} {r['hausdorff']:>9.4f}")
    if res["evaluated"]:
        click.echo(f"{'mean':<40} {res['mean_chamfer']:>9.4f} {res['mean_hausdorff']:>9.4f}")
    if as_json:
        with open(as_json, "w") as fh:
            json.dump(res, fh, indent=2)
    sys.exit(1 if res["failed"] or not res["evaluated"] else 0)


if __name__ == "__main__":
    main()
