"""The review server's API and its refusals: token, paths, Host and Origin."""

from __future__ import annotations

import http.client
import json

import numpy as np
import pytest

from bptdata.dataset import iter_records
from bptdata.review import ReviewIndex, read_decisions


def request(server, method, path, body=None, headers=None, token=True):
    """A raw request (http.client sends the path exactly as given)."""
    conn = http.client.HTTPConnection(server.host, server.port, timeout=60)
    h = {"Host": f"127.0.0.1:{server.port}", **(headers or {})}
    if token:
        h["X-Review-Token"] = server.token
    if body is not None:
        body = json.dumps(body).encode()
        h.setdefault("Content-Type", "application/json")
        h.setdefault("Origin", f"http://127.0.0.1:{server.port}")
    conn.request(method, path, body=body, headers=h)
    r = conn.getresponse()
    data = r.read()
    conn.close()
    return r.status, data


def test_index_orders_by_distance_to_threshold_and_reads_no_mesh(dataset):
    ix = ReviewIndex(dataset)
    kept = sum(1 for _ in iter_records(dataset, columns=["uid"]))
    assert ix.n > kept  # the filter rejects are there too
    assert set(ix.reasons) >= {"kept", "dense_uniform"}
    d = np.abs(ix.quality[ix.order] - ix.threshold)
    d = np.where(np.isnan(d), np.inf, d)
    assert np.all(d[1:] >= d[:-1])
    assert all(len(s) == 64 for s in ix.sha256)


def test_page_filters_and_decides(server, dataset):
    status, data = request(server, "GET", "/api/page?reason=dense_uniform&limit=5")
    page = json.loads(data)
    assert status == 200 and page["total"] >= 1
    assert {it["reason"] for it in page["items"]} == {"dense_uniform"}
    folder = page["items"][0]["folder"]
    status, data = request(server, "GET", f"/api/page?folder={folder}&min=0.9")
    assert all(it["folder"] == folder and it["quality"] >= 0.9 for it in json.loads(data)["items"])
    it = page["items"][0]
    status, data = request(server, "POST", "/api/decide", {"id": it["id"], "decision": "keep"})
    assert status == 200, data
    assert read_decisions(dataset / "review.jsonl") == {it["sha256"]: ("keep", "")}
    status, data = request(server, "GET", "/api/page?status=decided")
    assert [x["id"] for x in json.loads(data)["items"]] == [it["id"]]
    status, data = request(server, "GET", f"/api/thumb/{it['id']}")  # a reject: from its file
    assert status == 200 and json.loads(data)["tokens"] > 0
    status, data = request(server, "GET", f"/api/mesh/{it['id']}")
    nv, nf = np.frombuffer(data[:8], "<u4")
    assert nf == it["faces"] and nv == it["vertices"]


@pytest.mark.parametrize(
    "path",
    [
        "/static/../manifest.json",
        "/static/..%2Fmanifest.json",
        "/static/%2e%2e/%2e%2e/etc/passwd",
        "/../../etc/passwd",
        "//etc/passwd",
        "/etc/passwd",
        "/static//etc/passwd",
        "/api/mesh/../../manifest.json",
        "/api/mesh/0/../../../etc/passwd",
        "/api/thumb/%2Fetc%2Fpasswd",
        "/manifest.json",
        "/review.jsonl",
        "/shard-00000.parquet",
        "/api/mesh/99999999",
        "/api/mesh/-1",
    ],
)
def test_paths_never_reach_the_disk(server, path):
    status, data = request(server, "GET", path)
    assert status == 404, (path, status)
    assert b"root:" not in data and b"shards" not in data


def test_every_request_needs_the_token(server):
    for path in ("/", "/static/app.js", "/api/meta", "/api/page", "/api/thumb/0", "/api/mesh/0"):
        assert request(server, "GET", path, token=False)[0] == 403, path
        assert request(server, "GET", path + "?token=wrong", token=False)[0] == 403, path
    assert request(server, "GET", f"/?token={server.token}", token=False)[0] == 200
    status, _ = request(server, "POST", "/api/decide", {"id": 0, "decision": "keep"}, token=False)
    assert status == 403
    assert not (server.log.path).exists()


def test_other_origins_and_hosts_are_refused(server):
    body = {"id": 0, "decision": "reject"}
    for origin in ("http://evil.example", "null", f"http://127.0.0.1:{server.port + 1}"):
        status, _ = request(server, "POST", "/api/decide", body, {"Origin": origin})
        assert status == 403, origin
    # a browser's cross-site fetch says so even with a stolen token
    status, _ = request(server, "GET", "/api/meta", headers={"Sec-Fetch-Site": "cross-site"})
    assert status == 403
    # DNS rebinding: a foreign name that resolves to 127.0.0.1
    status, _ = request(server, "GET", "/api/meta", headers={"Host": "evil.example:80"})
    assert status == 403
    # a form post (no JSON) cannot decide either
    status, _ = request(server, "POST", "/api/decide", body, {"Content-Type": "text/plain"})
    assert status == 415
    assert not server.log.path.exists()


def test_bad_decisions_are_refused(server):
    for body in (
        {"id": "0", "decision": "keep"},
        {"id": 10**9, "decision": "keep"},
        {"id": 0, "decision": "delete"},
        {"decision": "keep"},
    ):
        assert request(server, "POST", "/api/decide", body)[0] == 400, body
    assert not server.log.path.exists()


def test_binds_loopback_by_default(dataset):
    from bptdata.review import ReviewServer

    s = ReviewServer(dataset, port=0)
    try:
        assert s.server_address[0] == "127.0.0.1"
        assert s.url.startswith("http://127.0.0.1:") and s.token in s.url
    finally:
        s.server_close()


def test_a_training_dataset_is_reviewed_through_its_meshes_dataset(reviewed, tmp_path):
    from bptdata.tokenize import tokenize_dataset

    meshes = reviewed[1]
    train = tmp_path / "train"
    tokenize_dataset(meshes, train, max_len=0, num_points=256)
    ix, mx = ReviewIndex(train), ReviewIndex(meshes)
    assert ix.kind == "train" and ix.reasons == mx.reasons  # the meshes dataset's rejects too
    kept = [i for i in range(ix.n) if ix.reason[i] == "kept"]
    sha = dict(zip(mx.source, mx.sha256))
    assert all(ix.tokens[i] > 0 and ix.sha256[i] == sha[ix.source[i]] for i in kept)
