"""The model commands: train, sample, export and eval."""

from __future__ import annotations

import math
import sys

import click

from .runner import resumable


@click.command()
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
@click.option(
    "--max-steps", type=click.IntRange(min=1), help="Optimizer steps (overrides the config)."
)
@click.option("--resume", is_flag=True, help="Continue from the run folder's latest checkpoint.")
@click.option("--device", help="Torch device (default: the local GPU, else cpu).")
@click.option(
    "--init",
    type=click.Path(exists=True),
    help="Start from these weights: a run folder, or a release file (with --config release).",
)
@click.option(
    "--workers",
    type=click.IntRange(min=0),
    help="Data loader workers per process (overrides [train] num_workers; fewer start when the "
    "data has too few rows).",
)
@click.option(
    "--force", is_flag=True, help="Start even when the memory estimate exceeds the machine's."
)
def train(data, out, config, max_steps, resume, device, init, workers, force):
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

    from ..dataset import DatasetError
    from ..train.loop import train as run_train

    hint = "run the same command with --resume to continue from the checkpoint"
    try:
        with resumable("train", hint):
            try:
                r = run_train(
                    data,
                    out,
                    config=config,
                    max_steps=max_steps,
                    resume=resume,
                    device=device,
                    init=init,
                    workers=workers,
                    force=force,
                )
            except (FileNotFoundError, ValueError, DatasetError) as exc:
                raise click.ClickException(str(exc)) from exc
    except SystemExit as exc:
        if exc.code in (130, 143):
            # stopped by a signal with its checkpoint saved and files closed: exit now, not
            # after the seconds torch's teardown takes (a Ctrl-C means stop)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(exc.code)
        raise
    if os.environ.get("RANK", "0") != "0":
        return  # under torchrun, rank 0 reports
    val = f", val loss {r['val_loss']:.4f}" if r["val_loss"] is not None else ""
    last = f", loss {r['losses'][-1]:.4f}" if r["losses"] else ""
    click.echo(f"step {r['step']}{last}{val}; checkpoint {r['checkpoint']}")


def _finite(ctx, param, value):
    """Refuse nan and inf (click's FloatRange lets nan through: it compares false)."""
    if value is not None and not math.isfinite(value):
        raise click.BadParameter(f"{value} is not a finite number")
    return value


@click.command()
@click.argument("run", type=click.Path(exists=True))
@click.option(
    "--input",
    "inputs",
    multiple=True,
    required=True,
    type=click.Path(exists=True, dir_okay=False),
    help="A mesh file, or a point cloud: .ply (vertices only), .xyz/.pts, .npy/.npz ((N, 3) or "
    "(N, 6) with normals), .pcd; normals are estimated where a cloud has none. Repeat for several.",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False),
    help="Output folder: new, empty, or one an earlier sample wrote.",
)
@click.option(
    "--temperature",
    type=click.FloatRange(min=0),
    callback=_finite,
    help="0 decodes greedily [default: 0.7; 0.5 for a release file].",
)
@click.option("--top-k", default=50, show_default=True, type=click.IntRange(min=0), help="0: off.")
@click.option(
    "--top-p",
    default=0.95,
    show_default=True,
    type=click.FloatRange(min=0, max=1, min_open=True),
    callback=_finite,
    help="1: off.",
)
@click.option(
    "--max-tokens",
    type=click.IntRange(min=5),
    help="Longest stream, EOS included (default: the model's context).",
)
@click.option(
    "--seed",
    default=0,
    show_default=True,
    type=click.IntRange(min=0, max=2**63 - 1),
    help="Seed of the point draw and decoding; with each input's content it seeds that "
    "input's own generator (the same sample whatever else the command samples).",
)
@click.option(
    "--batch-size",
    default=8,
    show_default=True,
    type=click.IntRange(min=1),
    help="Inputs decoded together.",
)
@click.option("--step", type=click.IntRange(min=0), help="Checkpoint step (default: the latest).")
@click.option("--device", help="Torch device (default: cuda if present, else cpu).")
@click.option("--no-grammar", is_flag=True, help="Draw as the authors do: no grammar mask.")
def sample(
    run,
    inputs,
    out,
    temperature,
    top_k,
    top_p,
    max_tokens,
    seed,
    batch_size,
    step,
    device,
    no_grammar,
):
    """Generate a mesh per --input with the model of RUN; write OUT/<input name>.obj.

    \b
    RUN is a run folder or the authors' released file (bpt-8-16-500m.pt).
    Every sample decodes: the sampler masks tokens that would break the stream
    (--no-grammar turns it off and counts the samples that do not decode).
    OUT/samples.json records each sample's stop reason (eos, max_tokens, context).
    Examples:
      bptdata sample runs/tiny --input chair.glb --input scan.ply --out samples/
      bptdata sample bpt-8-16-500m.pt --input chair.glb --out samples/ --seed 1
    """
    from ..train.sampler import sample as run_sample

    try:
        rows = run_sample(
            run,
            list(inputs),
            out,
            temperature=temperature,
            top_k=top_k,
            top_p=top_p,
            max_tokens=max_tokens,
            seed=seed,
            batch_size=batch_size,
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


@click.command()
@click.argument("run", type=click.Path(exists=True))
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

    from ..train.export import export_release

    try:
        path = export_release(run, out, step, torch.bfloat16 if bf16 else None)
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {path} ({fmt} format)")


@click.command("eval")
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

    from ..train.eval import evaluate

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
