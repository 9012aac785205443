"""``bptdata demo``: a generated corpus (:mod:`.corpus`) and the whole chain on it (:mod:`.run`)."""

from .corpus import DemoCorpus, generate_corpus, lattice_surface, noisy_scan
from .run import DEMO_MARKER, render_results, run_demo
from .shapes import BUILDERS, build_asset

__all__ = [
    "BUILDERS",
    "DEMO_MARKER",
    "DemoCorpus",
    "build_asset",
    "generate_corpus",
    "lattice_surface",
    "noisy_scan",
    "render_results",
    "run_demo",
]
