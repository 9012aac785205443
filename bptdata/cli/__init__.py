"""The ``bptdata`` command line: a thin layer over the package's functions.

The commands live in :mod:`bptdata.cli.data` and :mod:`bptdata.cli.model`; this module makes
the group and the console script.
"""

from __future__ import annotations

import click

from .. import __version__
from .data import decode, demo, encode, ingest, stats, tokenize
from .model import eval_cmd, export, sample, train
from .review import review
from .runner import DEBUG_ENV, OneLineErrors, held_sigint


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
      bptdata review data/meshes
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


for _command in (
    encode,
    decode,
    tokenize,
    ingest,
    stats,
    review,
    demo,
    train,
    sample,
    export,
    eval_cmd,
):
    main.add_command(_command)
