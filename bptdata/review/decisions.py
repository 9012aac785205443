"""A curator's decisions: an append-only JSON-lines file in the dataset folder.

Each line is one decision as it was made: ``{"file_sha256", "source", "decision", "note",
"time"}``, ``decision`` one of ``keep``, ``reject`` or ``clear`` (an undo back to no decision).
A file's decision is its last line, so the file is only ever appended to and a killed server
loses nothing but the line it was writing. Decisions follow the file's bytes (sha256), not its
path: a renamed or moved file keeps its decision.

Example
-------
>>> from bptdata.review import DecisionLog, read_decisions
>>> log = DecisionLog("data/meshes/review.jsonl")  # doctest: +SKIP
>>> log.append("9f2c...", "kit/chair.glb", "reject", note="a scan")  # doctest: +SKIP
>>> read_decisions("data/meshes/review.jsonl")["9f2c..."]  # doctest: +SKIP
('reject', 'a scan')
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from pathlib import Path

#: the decisions file's name inside a dataset folder
DECISIONS_FILE = "review.jsonl"
#: what a line may decide; ``clear`` undoes the file's earlier decision
DECISIONS = ("keep", "reject", "clear")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")


class DecisionsError(ValueError):
    """A decisions file that cannot be read: the message names the file, the line and why."""


def check_decision(sha256: str, decision: str, note: str = "") -> None:
    """Raise ValueError unless ``sha256`` is 64 hex digits, ``decision`` in :data:`DECISIONS`
    and ``note`` a string of at most 2000 characters."""
    if not isinstance(sha256, str) or not _SHA256.match(sha256):
        raise ValueError("file_sha256 must be 64 lower-case hex digits")
    if decision not in DECISIONS:
        raise ValueError(f"decision must be one of {', '.join(DECISIONS)}, not {decision!r}")
    if not isinstance(note, str) or len(note) > 2000:
        raise ValueError("note must be a string of at most 2000 characters")


def iter_lines(path: str | os.PathLike) -> list[dict]:
    """Every decision line of ``path`` in order (a missing file has none).

    A last line without its newline (the server killed while writing it) is ignored; any other
    line that is not a valid decision raises :class:`DecisionsError` naming the line.
    """
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return []
    except (OSError, UnicodeDecodeError) as exc:
        raise DecisionsError(f"{p}: cannot read the decisions ({exc})") from None
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    elif lines:
        lines.pop()  # written in part when the server died: never acted on
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            if not isinstance(d, dict):
                raise ValueError("not a JSON object")
            check_decision(d.get("file_sha256"), d.get("decision"), d.get("note", ""))
        except ValueError as exc:  # JSONDecodeError too
            raise DecisionsError(f"{p}: line {n}: {exc}") from None
        out.append(d)
    return out


def latest(lines: list[dict]) -> dict[str, dict]:
    """Each file's last decision line by sha256 (files whose last decision is ``clear``
    left out)."""
    last: dict[str, dict] = {}
    for d in lines:
        last[d["file_sha256"]] = d
    return {k: d for k, d in last.items() if d["decision"] != "clear"}


def read_decisions(path: str | os.PathLike) -> dict[str, tuple[str, str]]:
    """The decisions in force in a decisions file: sha256 -> (``keep`` or ``reject``, note).

    Raises
    ------
    DecisionsError
        When the file exists but a line is not a decision (naming the line).
    FileNotFoundError
        When there is no such file.
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such decisions file (bptdata review writes one)")
    return {k: (d["decision"], d.get("note", "")) for k, d in latest(iter_lines(path)).items()}


class DecisionLog:
    """The decisions file of one review: appends a line per decision, at once, under a lock.

    Each append is written with one ``write`` call and fsynced before it returns, so a decision
    the page was told about is on disk.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._lines = iter_lines(self.path)
        self._fix_torn_tail()

    def _fix_torn_tail(self) -> None:
        """Cut a torn last line (the server killed while writing it, never acted on), so the
        next line starts on its own."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return
        if data and not data.endswith(b"\n"):
            with open(self.path, "r+b") as fh:
                fh.truncate(data.rfind(b"\n") + 1)

    def current(self) -> dict[str, dict]:
        """The decision in force per sha256 (see :func:`latest`)."""
        with self._lock:
            return latest(self._lines)

    def lines(self) -> list[dict]:
        with self._lock:
            return list(self._lines)

    def append(self, sha256: str, source: str, decision: str, note: str = "") -> dict:
        """Record one decision; return its line. Raises ValueError for a bad decision."""
        check_decision(sha256, decision, note)
        line = {
            "file_sha256": sha256,
            "source": str(source),
            "decision": decision,
            "note": note,
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        data = (json.dumps(line, ensure_ascii=False, sort_keys=True) + "\n").encode("utf-8")
        with self._lock:
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            self._lines.append(line)
        return line
