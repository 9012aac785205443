"""``bptdata stats``: compression, AVD@t and size statistics of a dataset, in the terminal,
as JSON and as an HTML report."""

from .compute import compute_stats, render_terminal, to_json, zyx_order
from .report import write_report

__all__ = ["compute_stats", "render_terminal", "to_json", "write_report", "zyx_order"]
