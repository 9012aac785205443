"""Chamfer and Hausdorff distances, and matching generated files to references by name."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from bptdata.train.eval import chamfer_hausdorff, evaluate

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # train_helpers
from train_helpers import small_meshes, write_meshes  # noqa: E402


def test_chamfer_hausdorff_known_values():
    a = np.stack(np.meshgrid(*[np.arange(8) * 0.1] * 3), -1).reshape(-1, 3)  # spacing 0.1
    assert chamfer_hausdorff(a, a) == (0.0, 0.0)
    b = a + [0.01, 0, 0]  # every nearest neighbour is the shifted twin
    cd, hd = chamfer_hausdorff(a, b)
    assert cd == pytest.approx(0.02, rel=1e-6) and hd == pytest.approx(0.01, rel=1e-6)
    far = np.vstack([a, [[5.0, 0.5, 0.5]]])  # one outlier: Hausdorff sees it
    assert chamfer_hausdorff(a, far)[1] > 3.9


def test_evaluate_matches_by_name(tmp_path):
    meshes = small_meshes()
    write_meshes(tmp_path / "ref", {"cube": meshes["cube"], "cone": meshes["cone"]})
    gen = tmp_path / "gen"
    # generated meshes live in the normalized frame; references in any frame and format
    write_meshes(gen, {"cube": meshes["cube"].copy().apply_scale(0.5), "cone": meshes["slab"]})
    write_meshes(gen, {"orphan": meshes["tet"]})
    trimesh.creation.box((3, 3, 3)).export(tmp_path / "ref" / "cube.glb")  # .obj is found first
    res = evaluate(gen, tmp_path / "ref", num_points=1024)
    rows = {r["name"]: r for r in res["rows"]}
    assert rows["cube"]["chamfer"] < 0.2  # same shape after normalization (sampling noise)
    assert rows["cone"]["chamfer"] > 2 * rows["cube"]["chamfer"]
    assert rows["orphan"]["error"].startswith("no reference named orphan")
    assert (res["evaluated"], res["failed"]) == (2, 1)
    assert res["mean_chamfer"] == pytest.approx(
        (rows["cube"]["chamfer"] + rows["cone"]["chamfer"]) / 2
    )


def test_evaluate_against_a_point_cloud(tmp_path):
    meshes = small_meshes()
    write_meshes(tmp_path / "gen", {"ico": meshes["ico"]})
    (tmp_path / "ref").mkdir()
    pts, _ = trimesh.sample.sample_surface(meshes["ico"], 5000, seed=1)
    np.save(tmp_path / "ref" / "ico.npy", pts * 7 + 3)  # any frame: normalized like meshes
    res = evaluate(tmp_path / "gen", tmp_path / "ref")
    assert res["rows"][0]["error"] is None and res["rows"][0]["chamfer"] < 0.2
