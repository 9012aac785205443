"""``bptdata review``: a local web page over a dataset where a curator keeps or rejects meshes.

The server answers only its own routes: the page and its assets (read once from the package,
by name), and the API, which names items by number (:class:`~bptdata.review.index.ReviewIndex`);
no part of a request becomes a path. It binds to 127.0.0.1 unless told otherwise, and every
request must carry the run's token (in the URL, ``?token=``, or the ``X-Review-Token`` header),
a ``Host`` of this server (against DNS rebinding) and, to decide, an ``Origin`` of this server.
Each decision is appended to ``DATASET/review.jsonl`` before the page is answered
(:class:`~bptdata.review.decisions.DecisionLog`).

Example
-------
>>> from bptdata.review import ReviewServer
>>> server = ReviewServer("data/meshes", port=0)  # doctest: +SKIP
>>> print(server.url)  # doctest: +SKIP
http://127.0.0.1:41234/?token=...
>>> server.serve_forever()  # doctest: +SKIP
"""

from __future__ import annotations

import hmac
import json
import math
import re
import secrets
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from .decisions import DECISIONS_FILE, DecisionLog
from .index import ReviewIndex
from .meshes import MeshStore, MeshUnavailable

#: the page's files, served by these names only (read from the package once)
ASSETS = {
    "app.js": "text/javascript; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}
#: most items one page request returns
MAX_PAGE = 500
#: the page's resources come from this server only: nothing is fetched from the network
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
_ITEM = re.compile(r"^/api/(thumb|mesh)/([0-9]{1,12})$")
_CODES = {"keep": 1, "reject": 2}


def asset_text(name: str) -> bytes:
    """One of the page's files as shipped in the package (``bptdata/review/static``)."""
    return (resources.files("bptdata.review") / "static" / name).read_bytes()


class ReviewServer(ThreadingHTTPServer):
    """The review server of one dataset: its index, meshes, decisions and token.

    Parameters
    ----------
    dataset : path-like
        A meshes or training dataset folder; the decisions go to ``DATASET/review.jsonl``.
    host, port : str, int
        Where to listen (port 0: any free port).
    token : str, optional
        The run's secret (default: a fresh random one).
    decisions : path-like, optional
        Another decisions file than ``DATASET/review.jsonl``.
    """

    daemon_threads = True

    def __init__(
        self, dataset, host: str = "127.0.0.1", port: int = 8765, token=None, decisions=None
    ):
        self.index = ReviewIndex(dataset, wait=False)  # the shards are read in the background
        self.store = MeshStore(self.index)
        self.log = DecisionLog(decisions or Path(dataset) / DECISIONS_FILE)
        self.token = token or secrets.token_urlsafe(24)
        self.assets = {name: asset_text(name) for name in ASSETS}
        self.page = asset_text("index.html")
        self.error = ""
        self._by_sha: dict[str, list[int]] = {}
        self.decided = np.zeros(0, dtype=np.int8)  # per item: 0 none, 1 keep, 2 reject
        self.notes: dict[int, str] = {}
        self.index.on_grow.append(self._grow)
        self._grow(0, self.index.n)
        super().__init__((host, port), Handler)
        self.host, self.port = self.server_address[0], self.server_address[1]
        names = {host, "127.0.0.1", "localhost"} | ({"[::1]"} if host in ("::1", "::") else set())
        self.hosts = {f"{h}:{self.port}" for h in names}
        self.origins = {f"http://{h}" for h in self.hosts}
        self.reader = threading.Thread(target=self._read_shards, daemon=True)
        self.reader.start()

    def _read_shards(self) -> None:
        try:
            self.index.read_shards()
        except Exception as exc:  # a damaged shard: the page says so, the rest still works
            self.error = str(exc)

    def _grow(self, old: int, new: int) -> None:
        """Items ``old..new`` were added to the index (under its lock): their decisions."""
        self.decided = np.concatenate([self.decided, np.zeros(new - old, np.int8)])
        current = self.log.current()
        for i in range(old, new):
            sha = self.index.sha256[i]
            if sha:
                self._by_sha.setdefault(sha, []).append(i)
                if sha in current:
                    self.decided[i] = _CODES[current[sha]["decision"]]
                    self.notes[i] = current[sha].get("note", "")

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    def _mark(self, sha: str, decision: str, note: str) -> None:
        for i in self._by_sha.get(sha, ()):
            self.decided[i] = _CODES.get(decision, 0)
            if decision == "clear":
                self.notes.pop(i, None)
            else:
                self.notes[i] = note

    def decide(self, i: int, decision: str, note: str = "") -> dict:
        """Record ``decision`` (keep, reject or clear) for item ``i``'s file; return the line."""
        sha = self.index.sha256[i]
        if not sha:
            raise ValueError("this item has no file sha256 to decide by")
        with self.index.lock:
            line = self.log.append(sha, self.index.source[i], decision, note)
            self._mark(sha, decision, note)
        return line

    def counts(self, ids: np.ndarray | None = None) -> dict:
        d = self.decided if ids is None else self.decided[ids]
        keep, reject = int((d == 1).sum()), int((d == 2).sum())
        return {"keep": keep, "reject": reject, "undecided": int(len(d) - keep - reject)}

    def page_json(self, q: dict) -> dict:
        """One page of the grid: the filtered items in order, from ``offset``, ``limit`` of them."""
        with self.index.lock:  # the background reader adds items: one view of them
            return self._page_json(q)

    def _page_json(self, q: dict) -> dict:
        ix = self.index
        reasons = [r for r in q.get("reason", "").split(",") if r]
        ids = ix.select(
            reasons,
            q.get("folder") or None,
            _num(q.get("min")),
            _num(q.get("max")),
            self.decided,
            q.get("status", "all"),
        )
        offset = max(0, int(_num(q.get("offset")) or 0))
        limit = min(MAX_PAGE, max(1, int(_num(q.get("limit")) or 60)))
        items = []
        for i in ids[offset : offset + limit].tolist():
            it = ix.item(i)
            it["tokens"] = self.store.tokens(i)
            it["decision"] = {1: "keep", 2: "reject"}.get(int(self.decided[i]), "")
            it["note"] = self.notes.get(i, "")
            items.append(it)
        return {
            "total": int(len(ids)),
            "offset": offset,
            "items": items,
            "counts": self.counts(ids),
            "all": self.counts(),
            **self.progress(),
        }

    def progress(self) -> dict:
        """How much of the dataset is read: ``{"complete", "shards_read", "shards", "error"}``."""
        ix = self.index
        return {
            "complete": ix.complete,
            "shards_read": ix.shards_read,
            "shards": len(ix.shards),
            "error": self.error,
        }

    def meta_json(self) -> dict:
        ix = self.index
        with ix.lock:
            reasons = dict(zip(*np.unique(np.asarray(ix.reason, dtype=object), return_counts=True)))
        reasons = {str(k): int(v) for k, v in reasons.items()}
        return {
            "dataset": str(ix.path),
            "kind": ix.kind,
            "threshold": ix.threshold,
            "items": ix.n,
            "reasons": reasons,
            "folders": ix.folders,
            "decisions": str(self.log.path),
            "all": self.counts(),
            **self.progress(),
        }

    def server_close(self) -> None:
        super().server_close()
        self.store.close()


def _num(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class Handler(BaseHTTPRequestHandler):
    """The routes; anything else is 404 and nothing is read from disk by a request's path."""

    server: ReviewServer
    protocol_version = "HTTP/1.1"
    server_version = "bptdata-review"
    sys_version = ""

    def log_message(self, format, *args):  # noqa: A002 - the stdlib's name
        pass  # the terminal shows the URL and the decisions file, not every request

    # ------------------------------------------------------------------ checks
    def _refuse(self, code: int, why: str) -> None:
        self._send(code, json.dumps({"error": why}).encode(), "application/json")

    def _allowed(self) -> tuple[bool, dict]:
        """Host and token checks of every request; the parsed query."""
        s = self.server
        if self.headers.get("Host", "") not in s.hosts:
            self._refuse(403, "unknown Host")
            return False, {}
        if self.headers.get("Sec-Fetch-Site", "same-origin") == "cross-site":
            self._refuse(403, "cross-site request")
            return False, {}
        query = {k: v[-1] for k, v in parse_qs(urlsplit(self.path).query).items()}
        token = self.headers.get("X-Review-Token") or query.get("token", "")
        if not hmac.compare_digest(token.encode(), s.token.encode()):
            self._refuse(403, "missing or wrong token (use the URL bptdata review printed)")
            return False, {}
        return True, query

    def _send(self, code: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Content-Security-Policy", CSP)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Cache-Control", "private, max-age=3600" if cache else "no-store")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj, code: int = 200) -> None:
        self._send(code, json.dumps(obj).encode(), "application/json")

    # ------------------------------------------------------------------ routes
    def do_GET(self):
        ok, q = self._allowed()
        if not ok:
            return
        s, path = self.server, urlsplit(self.path).path
        if path == "/":
            page = s.page.replace(b"__TOKEN__", s.token.encode())
            return self._send(200, page, "text/html; charset=utf-8")
        if path.startswith("/static/") and path[8:] in ASSETS:
            name = path[8:]
            return self._send(200, s.assets[name], ASSETS[name], cache=True)
        if path == "/api/meta":
            return self._json(s.meta_json())
        if path == "/api/page":
            return self._json(s.page_json(q))
        m = _ITEM.match(path)
        if m and int(m.group(2)) < s.index.n:
            i = int(m.group(2))
            try:
                if m.group(1) == "thumb":
                    return self._json(s.store.thumbnail(i))
                return self._send(200, s.store.mesh_bytes(i), "application/octet-stream")
            except MeshUnavailable as exc:
                return self._refuse(410, str(exc))
        return self._refuse(404, "no such page")

    do_HEAD = do_GET

    def do_POST(self):
        ok, _ = self._allowed()
        if not ok:
            return
        s = self.server
        if self.headers.get("Origin") not in s.origins:
            return self._refuse(403, "decisions are taken from this server's own page only")
        if urlsplit(self.path).path != "/api/decide":
            return self._refuse(404, "no such page")
        if not self.headers.get("Content-Type", "").startswith("application/json"):
            return self._refuse(415, "send JSON")
        try:
            n = int(self.headers.get("Content-Length", "0"))
            if not 0 < n <= 10_000:
                raise ValueError("a decision is a small JSON object")
            body = json.loads(self.rfile.read(n))
            i = body["id"]
            if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < s.index.n:
                raise ValueError("id must be an item number")
            line = s.decide(i, body.get("decision"), body.get("note", ""))
        except (ValueError, KeyError, TypeError) as exc:
            return self._refuse(400, str(exc))
        self._json({"line": line, "all": s.counts()})
