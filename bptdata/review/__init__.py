"""``bptdata review``: a curator looks at a dataset's meshes and keeps or rejects them.

:class:`ReviewServer` serves a local page over a meshes or training dataset (:mod:`.server`);
:class:`ReviewIndex` is what it shows (:mod:`.index`), :class:`MeshStore` its meshes and
thumbnails (:mod:`.meshes`); every decision is a line of ``DATASET/review.jsonl``
(:mod:`.decisions`), which ``bptdata ingest --overrides`` applies.
"""

from .decisions import DECISIONS_FILE, DecisionLog, DecisionsError, read_decisions
from .index import ReviewIndex
from .meshes import MeshStore
from .server import ReviewServer

__all__ = [
    "DECISIONS_FILE",
    "DecisionLog",
    "DecisionsError",
    "MeshStore",
    "ReviewIndex",
    "ReviewServer",
    "read_decisions",
]
