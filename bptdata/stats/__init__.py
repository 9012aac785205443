"""``bptdata stats``: compression, AVD@t and size statistics of a dataset, in the terminal,
as JSON and as an HTML report."""

from .compute import compute_stats
from .report import write_report
from .shard import zyx_order
from .terminal import render_terminal, to_json

__all__ = ["compute_stats", "render_terminal", "to_json", "write_report", "zyx_order"]
