"""The review page in a real browser (Debian's chromium, headless, driven by Playwright):
filter, open a 3D view, decide with the keyboard, reload, then ingest the decisions."""

from __future__ import annotations

import io
import os
import shutil

import numpy as np
import pytest

from bptdata.dataset import iter_records, read_rejects, sha256_file
from bptdata.ingest import ingest
from bptdata.ingest.config import load_pipeline
from bptdata.ingest.overrides import with_overrides
from bptdata.review import read_decisions

CHROMIUM = os.environ.get("BPTDATA_CHROMIUM", "/usr/bin/chromium")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture
def browser_page(tmp_path):
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install chromium): browser test skipped")
    sync_api = pytest.importorskip("playwright.sync_api", reason="the dev extra's playwright")
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=CHROMIUM, headless=True, args=FLAGS
        )
        page = ctx.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("requestfailed", lambda r: errors.append(f"{r.url}: {r.failure}"))
        yield page, errors
        ctx.close()


def grey(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("L")).astype(np.int16)


def changed(a: np.ndarray, b: np.ndarray) -> int:
    return int((np.abs(a - b) > 30).sum())


def cards(page):
    return page.eval_on_selector_all(
        ".card", "els => els.map(e => [Number(e.dataset.id), e.className])"
    )


def test_review_in_a_browser_then_ingest_the_decisions(server, browser_page, reviewed, tmp_path):
    page, errors = browser_page
    offsite = []
    page.on(
        "request",
        lambda r: None if r.url.startswith(server.url.split("/?")[0]) else offsite.append(r.url),
    )
    page.goto(server.url)
    page.wait_for_selector(".card")
    n_all = len(cards(page))

    # filter to one reject reason: only its cards remain
    page.select_option("#f-reason", "dense_uniform")
    page.wait_for_function(
        "() => [...document.querySelectorAll('.card .reason')].every(e => e.textContent.includes('dense_uniform'))"
    )
    scans = cards(page)
    assert 0 < len(scans) < n_all

    # the 3D view: drawn, and the wireframe draws more dark lines over the surface
    page.keyboard.press("Enter")
    page.wait_for_selector("#viewer[data-loaded]", timeout=60_000)
    shaded = grey(page.locator("#canvas").screenshot())
    assert (shaded < 250).sum() > 5000  # the mesh covers part of the white canvas
    page.keyboard.press("w")
    page.wait_for_selector("#viewer[data-wireframe=true]")
    wired = grey(page.locator("#canvas").screenshot())
    assert changed(shaded, wired) > 1000  # the lines over the faces
    box = page.locator("#canvas").bounding_box()  # orbit: a drag turns the mesh
    page.mouse.move(box["x"] + 200, box["y"] + 200)
    page.mouse.down()
    page.mouse.move(box["x"] + 400, box["y"] + 260, steps=5)
    page.mouse.up()
    assert changed(wired, grey(page.locator("#canvas").screenshot())) > 1000
    page.keyboard.press("Escape")
    assert page.locator("#viewer").is_hidden()

    # keep the first scan (the filters rejected it) with the keyboard, with a note
    page.keyboard.press("c")
    page.keyboard.type("an artist's sculpt")
    page.keyboard.press("Enter")
    page.keyboard.press("k")
    page.wait_for_selector(f'.card.keep[data-id="{scans[0][0]}"]')

    # back to everything: reject the first kept artist file, then undo a mistake
    page.select_option("#f-reason", "kept")
    page.wait_for_function(
        "() => [...document.querySelectorAll('.card .reason')].every(e => e.textContent.startsWith('kept'))"
    )
    artist = cards(page)
    page.keyboard.press("x")  # reject artist[0], move to artist[1]
    page.keyboard.press("x")  # reject artist[1] by mistake ...
    page.wait_for_selector(f'.card.reject[data-id="{artist[1][0]}"]')
    page.keyboard.press("u")  # ... and undo it
    page.wait_for_selector(f'.card:not(.reject)[data-id="{artist[1][0]}"]')
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowLeft")
    assert page.inner_text("#counts").startswith("decided 2 of")

    # reload: the decisions are on disk and shown again
    page.reload()
    page.wait_for_selector(".card")
    got = dict(cards(page))
    assert "keep" in got[scans[0][0]] and "reject" in got[artist[0][0]]
    assert "reject" not in got[artist[1][0]]
    assert page.inner_text("#counts").startswith("decided 2 of")
    assert not errors and not offsite, (errors, offsite)

    # ingest with the decisions: the scan kept, the artist file reviewed_reject, twice the same
    ix = server.index
    decisions = read_decisions(server.log.path)
    assert decisions == {
        ix.sha256[scans[0][0]]: ("keep", "an artist's sculpt"),
        ix.sha256[artist[0][0]]: ("reject", ""),
    }
    corpus = reviewed[0]
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        ingest([corpus], out, with_overrides(load_pipeline("default"), server.log.path))
        outs.append(out)
    kept = {
        r["source"]: r["review_overrode"]
        for r in iter_records(outs[0], ["source", "review_overrode"])
    }
    rej = {r["source"]: r["reason"] for r in read_rejects(outs[0]).to_pylist()}
    before = {r["source"] for r in iter_records(reviewed[1], ["source"])}
    assert kept[ix.source[scans[0][0]]] == "dense_uniform"
    assert rej[ix.source[artist[0][0]]] == "reviewed_reject"
    assert set(kept) == (before - {ix.source[artist[0][0]]}) | {ix.source[scans[0][0]]}
    digests = [{p.name: sha256_file(p) for p in o.iterdir() if p.is_file()} for o in outs]
    assert digests[0] == digests[1]
    shutil.rmtree(outs[1])
