"""``python -m bptdata.cli`` (torchrun ``-m bptdata.cli``): the bptdata command."""

from . import main

main()
