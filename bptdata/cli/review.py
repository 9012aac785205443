"""The ``review`` command: a local page to keep or reject a dataset's meshes."""

from __future__ import annotations

import click


@click.command()
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--port",
    default=8765,
    show_default=True,
    type=click.IntRange(0, 65535),
    help="Port to listen on (0: any free one).",
)
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Address to bind; anything but 127.0.0.1 lets other machines try the token.",
)
def review(dataset, port, host):
    """Open a local web page over DATASET (meshes or training) to keep or reject meshes.

    \b
    The grid puts first the meshes whose quality score is nearest the filter's threshold;
    filter by reason, folder and score; a click opens a 3D view. Keys: k keep, x reject,
    u undo, arrows or n/p move, Enter 3D view, w wireframe. Each decision is appended at
    once to DATASET/review.jsonl; apply them with ingest --overrides.
    Example:
      bptdata review data/meshes
      bptdata ingest assets/ --out data/meshes-reviewed --overrides data/meshes/review.jsonl
    """
    from ..dataset import DatasetError
    from ..dataset.write import arrow_without_pandas
    from ..review import DecisionsError, ReviewServer

    arrow_without_pandas()  # this process is the command's: no pandas needed

    try:
        server = ReviewServer(dataset, host=host, port=port)
    except (DatasetError, DecisionsError) as exc:
        raise click.ClickException(str(exc)) from exc
    except OSError as exc:
        raise click.ClickException(f"cannot listen on {host}:{port}: {exc.strerror}") from exc
    click.echo(f"{len(server.index.shards)} shards; decisions go to {server.log.path}", err=True)
    click.echo(f"open {server.url}", err=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        click.echo("stopped; every decision is in the file", err=True)
    finally:
        server.server_close()
