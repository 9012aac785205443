"""The file's own evidence (mesh nodes, materials) travels from the loader to the metrics."""

from __future__ import annotations

import numpy as np
import trimesh

from bptdata.io.load import load_mesh
from bptdata.metrics import measure
from bptdata.quality_model import FEATURES, features
from bptdata.quantize import preprocess


def colored_box(color, at) -> trimesh.Trimesh:
    box = trimesh.creation.box().apply_translation(at)
    material = trimesh.visual.material.PBRMaterial(name=f"m{color}", baseColorFactor=color)
    box.visual = trimesh.visual.TextureVisuals(material=material)
    return box


def test_a_glb_of_three_nodes_and_two_materials(tmp_path):
    red, blue = (255, 0, 0, 255), (0, 0, 255, 255)
    scene = trimesh.Scene()
    for k, color in enumerate((red, blue, red)):
        scene.add_geometry(colored_box(color, (3 * k, 0, 0)), node_name=f"part{k}")
    path = tmp_path / "kit.glb"
    path.write_bytes(scene.export(file_type="glb"))
    raw = load_mesh(path)
    assert (raw.mesh_nodes, raw.materials) == (3, 2)
    q = preprocess(raw.vertices, raw.faces)
    m = measure(
        q.vertices,
        q.faces,
        raw.vertices,
        len(raw.faces),
        q.collapsed,
        mesh_nodes=raw.mesh_nodes,
        materials=raw.materials,
    )
    m["num_faces"], m["num_vertices"] = len(q.faces), len(q.vertices)
    assert (m["mesh_nodes"], m["materials"]) == (3, 2)
    x = dict(zip(FEATURES, features(m)))
    assert np.isclose(x["log_materials"], np.log10(2)) and np.isclose(
        x["log_mesh_nodes"], np.log10(3)
    )


def test_a_format_without_materials_says_none(tmp_path):
    path = tmp_path / "scan.off"
    trimesh.creation.icosphere(subdivisions=2).export(path)
    raw = load_mesh(path)
    assert (raw.mesh_nodes, raw.materials) == (1, 0)
    x = dict(
        zip(
            FEATURES,
            features(
                {
                    "materials": 0,
                    "mesh_nodes": 0,
                    "components": 1,
                    "boundary_edges": 0,
                    "duplicate_faces": 0,
                    "faces_raw": 1,
                }
            ),
        )
    )
    assert np.isnan(x["log_materials"]) and np.isnan(x["log_mesh_nodes"])  # missing, not zero
