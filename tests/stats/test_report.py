"""``bptdata stats --report``: the HTML page, its PNG plots and thumbnails, opened in Chromium."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from PIL import Image

from bptdata.cli import main
from bptdata.quantize import preprocess
from bptdata.stats import compute_stats
from bptdata.stats.lookup import find_reject_geometry
from bptdata.stats.render import SPLAT_FACES, render_mesh
from bptdata.stats.report import write_report

from .test_stats import write_dataset

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",  # containers often have a tiny /dev/shm
]
# written into the page copy the browser opens: every <img> with its load state and size
_IMG_CHECK = (
    "<script>window.addEventListener('load',function(){var r=[];"
    "document.querySelectorAll('img').forEach(function(i){"
    "r.push([i.getAttribute('src'),i.complete,i.naturalWidth,i.naturalHeight])});"
    "var p=document.createElement('pre');p.id='imgcheck';p.textContent=JSON.stringify(r);"
    "document.body.appendChild(p);});</script>"
)


def _q(mesh: trimesh.Trimesh):
    q = preprocess(mesh.vertices, mesh.faces)
    return q.vertices, q.faces


@pytest.fixture(scope="module")
def report_case(tmp_path_factory):
    """A meshes dataset with kept meshes and rejects whose sources sit in an asset folder."""
    root = tmp_path_factory.mktemp("report")
    assets = root / "assets"
    assets.mkdir()
    trimesh.creation.icosphere(3).export(assets / "dense.obj")
    trimesh.creation.box().export(assets / "tiny.obj")
    (assets / "broken.obj").write_text("this is not an obj\n")
    kept = [
        ("box.obj", *_q(trimesh.creation.box(extents=(1, 2, 3)))),
        ("sphere.obj", *_q(trimesh.creation.icosphere(2))),
        ("torus.obj", *_q(trimesh.creation.torus(1.0, 0.35, 24, 12))),
        ("cyl.obj", *_q(trimesh.creation.cylinder(0.5, 2.0, sections=16))),
    ]
    rejects = [
        {"source": "dense.obj", "stage": "filter", "reason": "overtessellated", "detail": "1280"},
        {"source": "tiny.obj", "stage": "filter", "reason": "too_few_faces", "detail": "12"},
        # changed since ingest: no longer loads
        {"source": "broken.obj", "stage": "filter", "reason": "noisy_surface", "detail": "0.9"},
        {"source": "gone.obj", "stage": "filter", "reason": "too_few_faces", "detail": "3"},
        # load-stage rejects are never re-loaded, even when the file is there
        {"source": "tiny.obj", "stage": "load", "reason": "unsafe_reference", "detail": "x"},
    ]
    ds = write_dataset(root / "ds", kept, "meshes", rejects, inputs={"roots": [str(assets)]})
    stats = compute_stats(ds)
    index = write_report(stats, root / "out")
    return root, ds, stats, index


def test_report_files(report_case):
    root, ds, stats, index = report_case
    page = index.read_text()
    srcs = re.findall(r"<img src='([^']+)'", page)
    plots = [s for s in srcs if not Path(s).name.startswith(("kept-", "reject-"))]
    assert {Path(s).name for s in plots} >= {
        "hist_faces.png",
        "hist_tokens.png",
        "hist_ratio.png",
        "avd.png",
        "ratio_vs_faces.png",
        "tokenizers.png",
    }
    kept = [s for s in srcs if "kept-" in s]
    rej = [s for s in srcs if "reject-" in s]
    assert len(kept) == 4
    # dense and tiny re-loaded from the asset folder; broken, gone and the load reject: none
    assert sorted(Path(s).name.rsplit("-", 1)[0] for s in rej) == [
        "reject-overtessellated",
        "reject-too_few_faces",
    ]
    assert re.search(r"reject-too_few_faces-\d\d.png' alt='tiny.obj'", page)
    assert "no thumbnail: source file not found" in page
    assert "no thumbnail: could not re-load broken.obj" in page
    assert "no thumbnail: rejected at load: not re-loaded" in page
    assert "Rejected rows hold no geometry" in page
    for s in srcs:
        im = np.asarray(Image.open(index.parent / s).convert("RGB"))
        assert im.std() > 5, s  # not a blank image
    thumb = np.asarray(Image.open(index.parent / kept[0]).convert("RGB"))
    assert (thumb < 250).any(axis=2).mean() > 0.05  # the mesh covers part of the thumbnail


def test_reject_geometry_through_training_dataset(tmp_path):
    v, f = _q(trimesh.creation.icosphere(1))
    meshes = write_dataset(tmp_path / "meshes", [("big.obj", v, f), ("ok.obj", v, f)], "meshes")
    train = write_dataset(
        tmp_path / "train",
        [("ok.obj", v, f)],
        "train",
        [{"source": "big.obj", "stage": "tokenize", "reason": "too_long", "detail": "x"}],
        inputs={"meshes_dir": str(meshes)},
    )
    gv, gf = find_reject_geometry(train, "big.obj")
    np.testing.assert_array_equal(gv, v)
    np.testing.assert_array_equal(gf, f)
    none, why = find_reject_geometry(train, "nowhere.obj")
    assert none is None and "not found" in why
    index = write_report(compute_stats(train), tmp_path / "out")
    assert "reject-too_long-00.png" in index.read_text()


def test_render_shapes_and_splat():
    v, f = _q(trimesh.creation.icosphere(3))
    a = np.asarray(render_mesh(v, f, 64))
    b = np.asarray(render_mesh(v, f, 64, perspective=True, azim=90))
    assert a.shape == (64, 64, 3) and (a < 250).any() and not np.array_equal(a, b)
    # a mesh over the splat threshold is drawn too, and covers about the same area
    big = trimesh.creation.icosphere(7)
    assert len(big.faces) > SPLAT_FACES
    s = np.asarray(render_mesh(big.vertices, big.faces, 64))
    p = np.asarray(render_mesh(v, f, 64))
    cov_s, cov_p = (s < 250).any(axis=2).mean(), (p < 250).any(axis=2).mean()
    assert abs(cov_s - cov_p) < 0.1 * cov_p
    empty = np.asarray(render_mesh(np.zeros((0, 3)), np.zeros((0, 3), int), 16))
    assert (empty == 255).all()


def test_cli_report(tmp_path, report_case):
    _, ds, _, _ = report_case
    r = CliRunner().invoke(main, ["stats", str(ds), "--report", str(tmp_path / "r"), "--json"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "r" / "index.html").exists()
    assert json.loads(r.stdout)["counts"]["rejected"] == 5


def _chromium(args: list[str], tmp: Path, timeout: int = 60) -> subprocess.CompletedProcess:
    profile = tmp / "chromium-profile"
    profile.mkdir(exist_ok=True)
    return subprocess.run(
        [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _loaded_images(page: Path, tmp: Path) -> list:
    check = page.with_name("check-" + page.name)
    check.write_text(page.read_text().replace("</body>", _IMG_CHECK + "</body>"))
    out = _chromium(["--virtual-time-budget=5000", "--dump-dom", check.as_uri()], tmp)
    m = re.search(r'<pre id="imgcheck">(.*?)</pre>', out.stdout, re.S)
    assert m, f"no image report in the DOM; stderr: {out.stderr[-2000:]}"
    return json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))


@pytest.mark.slow
@pytest.mark.skipif(not shutil.which(CHROMIUM), reason="Debian's chromium is not installed")
def test_report_in_headless_chromium(report_case, tmp_path):
    _, _, _, index = report_case
    shot = tmp_path / "shot.png"
    out = _chromium(["--window-size=1280,2400", f"--screenshot={shot}", index.as_uri()], tmp_path)
    assert shot.exists(), out.stderr[-2000:]
    im = np.asarray(Image.open(shot).convert("RGB")).astype(np.int16)
    assert im.std() > 10  # not a blank page
    assert len(np.unique(im.reshape(-1, 3), axis=0)) > 200  # plots and shaded thumbnails
    images = _loaded_images(index, tmp_path)
    assert len(images) == 7 + 4 + 2
    broken = [src for src, complete, w, h in images if not complete or w == 0 or h == 0]
    assert broken == []
    sizes = {src: (w, h) for src, _, w, h in images}
    assert sizes["img/kept-000.png"] == (176, 176)


@pytest.mark.skipif(not shutil.which(CHROMIUM), reason="Debian's chromium is not installed")
def test_chromium_check_sees_a_broken_image(tmp_path):
    page = tmp_path / "index.html"
    (tmp_path / "ok.png").write_bytes(b"")
    Image.new("RGB", (8, 5), (0, 0, 0)).save(tmp_path / "ok.png")
    page.write_text("<html><body><img src='ok.png'><img src='missing.png'></body></html>")
    images = {src: w for src, _, w, _ in _loaded_images(page, tmp_path)}
    assert images == {"ok.png": 8, "missing.png": 0}
