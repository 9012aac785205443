"""A curator's decisions applied during ingest: the step after the filters.

``bptdata review`` writes decisions by file sha256 (:mod:`bptdata.review.decisions`);
``bptdata ingest --overrides FILE`` (or ``[review] overrides`` in a pipeline TOML) reads them
once when the run starts (:func:`with_overrides`), so the run, its resume and its manifest see
the same decisions. A file a curator rejected is rejected as ``reviewed_reject`` (stage
``review``); a file a curator kept is kept even where a filter rejected it, its row saying so
(``review`` = ``keep``, ``review_overrode`` = the filter's reason). A file that did not load
cannot be kept: decisions act on measured meshes only.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from typing import TYPE_CHECKING

from .config import with_overrides  # noqa: F401  (where a reader of this module looks for it)

if TYPE_CHECKING:
    from .config import ReviewConfig

REVIEW_COLUMNS = ("review", "review_overrode")


@lru_cache(maxsize=4)
def _by_sha(decisions: tuple) -> dict[str, tuple[str, str]]:
    return {sha: (d, note) for sha, d, note in decisions}


def apply_review(
    verdict: tuple[str, str] | None,
    file_sha256: str,
    m: dict,
    cfg: ReviewConfig,
    add_quality: Callable[[], None],
) -> tuple[str, str, str] | None:
    """The outcome of a measured file after its curator's decision, if any.

    Parameters
    ----------
    verdict : (reason, detail) or None
        What the filters said (:func:`bptdata.ingest.filters.apply_filters`).
    file_sha256 : str
        The sha256 of the file's bytes: what decisions are matched by.
    m : dict
        The file's metrics; a kept file gets the :data:`REVIEW_COLUMNS`.
    add_quality : callable
        Adds the quality measures to ``m`` (a kept row carries them; a filter that fired
        early may have left them out).

    Returns
    -------
    ``(stage, reason, detail)`` of the reject, or None to keep the file.
    """
    decision, note = _by_sha(cfg.decisions).get(file_sha256, ("", ""))
    if decision == "reject":
        detail = "rejected by a curator" + (f": {note}" if note else "")
        if verdict:
            detail += f" (the filters too: {verdict[0]})"
        return "review", "reviewed_reject", detail
    if decision != "keep" and verdict:
        return "filter", verdict[0], verdict[1]
    m["review"] = decision
    m["review_overrode"] = verdict[0] if verdict else ""
    if verdict and "quality" not in m:
        add_quality()
    return None
