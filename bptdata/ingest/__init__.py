"""``bptdata ingest``: folders of 3D assets to a curated, de-duplicated meshes dataset.

>>> from bptdata.ingest import ingest
>>> manifest = ingest(["assets/"], "data/meshes", pipeline="default", workers=4)  # doctest: +SKIP
"""

from .stage import ingest, summary_table

__all__ = ["ingest", "summary_table"]
