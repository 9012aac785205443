"""Column layouts of bptdata's datasets and the mesh uid, in one place.

A *meshes* dataset (``bptdata ingest``) holds quantized meshes and their metrics; a *training*
dataset (``bptdata tokenize``) adds BPT tokens and surface points. Both have a rejects table with
the same layout. Nested integer triples are ``list<fixed_size_list<.., 3>>`` so every reader
(pyarrow, pandas, polars, DuckDB, Hugging Face datasets) sees an (N, 3) shape.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pyarrow as pa

TRIPLE_I16 = pa.list_(pa.list_(pa.int16(), 3))
TRIPLE_I32 = pa.list_(pa.list_(pa.int32(), 3))
TRIPLE_F16 = pa.list_(pa.list_(pa.float16(), 3))

#: columns every meshes-dataset row starts with; the ingest metrics follow them
MESH_FIELDS = [
    pa.field("uid", pa.string()),  # hash of the canonical quantized mesh
    pa.field("source", pa.string()),  # path relative to its input root, POSIX separators
    pa.field("root", pa.int32()),  # which input root: an index into the manifest's inputs
    pa.field("vertices", TRIPLE_I16),  # (V, 3) quantized 0..127, x y z, reference order
    pa.field("faces", TRIPLE_I32),  # (F, 3) vertex indices, reference order
    pa.field("num_vertices", pa.int32()),
    pa.field("num_faces", pa.int32()),
]

#: the quality measures and score (bptdata.quality, bptdata.quality_model), last of the metrics
QUALITY_FIELDS = [
    pa.field("coplanar_pair_share", pa.float32()),  # interior edges whose two faces are coplanar
    pa.field("quad_pair_share", pa.float32()),  # faces in a coplanar convex pair (a split quad)
    pa.field("crease_share", pa.float32()),  # interior edges with a dihedral angle over 40 deg
    pa.field(
        "smooth_share", pa.float32()
    ),  # interior edges between 2 and 40 deg: a continuous spread
    pa.field("concave_share", pa.float32()),  # concave among consistently oriented bent edges
    pa.field("dihedral_mode_share", pa.float32()),  # bent edges in the 8 commonest 1-deg bins
    pa.field("right_angle_share", pa.float32()),  # faces with a corner within 1 deg of 90
    pa.field("sliver_share", pa.float32()),  # faces with a corner under 10 deg
    pa.field("corner_mode_share", pa.float32()),  # corners in the 8 commonest 1-deg bins
    pa.field("axis_normal_share", pa.float32()),  # faces whose normal is along an axis
    pa.field("mirror_share", pa.float32()),  # vertices whose mirror image is a vertex (best axis)
    pa.field("ring_share", pa.float32()),  # vertices on a crowded coordinate plane (best axis)
    pa.field("valence_regular_share", pa.float32()),  # interior vertices of valence 5, 6 or 7
    pa.field("quad_match_share", pa.float32()),  # faces paired across both's longest edge
    pa.field("quad_regular_share", pa.float32()),  # interior vertices of 4 quad edges
    pa.field("pole_share", pa.float32()),  # interior vertices of 3 or 5 quad edges
    pa.field("part_area_cv", pa.float32()),  # face-area std / mean within parts (weighted)
    pa.field("part_edge_cv", pa.float32()),  # edge-length std / mean within parts (weighted)
    pa.field("log_closed_parts", pa.float32()),  # log10(1 + parts without a boundary edge)
    pa.field("quality", pa.float32()),  # 0..1, higher is more artist-like (quality_model.json)
]
QUALITY_NAMES = [f.name for f in QUALITY_FIELDS]

#: the metric columns of a meshes dataset, in order (after MESH_FIELDS): bptdata.metrics.measure
METRIC_FIELDS = [
    pa.field("faces_raw", pa.int32()),  # triangles as loaded (scene flattened)
    pa.field("vertices_raw", pa.int32()),  # vertices as loaded
    pa.field("collapsed_faces", pa.int32()),  # faces quantization made degenerate
    pa.field("collapsed_share", pa.float32()),  # collapsed_faces / faces_raw
    pa.field("duplicate_faces", pa.int32()),  # faces dropped as repeats after quantization
    pa.field("num_edges", pa.int32()),  # unique undirected edges
    pa.field("boundary_edges", pa.int32()),  # edges with one face
    pa.field("nonmanifold_edges", pa.int32()),  # edges with three or more faces
    pa.field("nonmanifold_edge_share", pa.float32()),  # nonmanifold_edges / num_edges
    pa.field("components", pa.int32()),  # connected parts (by shared vertices)
    pa.field("edge_length_cv", pa.float32()),  # std / mean of edge lengths
    pa.field("valence_mean", pa.float32()),  # mean vertex valence (edges per vertex)
    pa.field("valence_std", pa.float32()),  # spread of vertex valence
    pa.field("valence6_share", pa.float32()),  # share of vertices of valence 6
    pa.field("flat_vertex_share", pa.float32()),  # interior vertices whose faces are coplanar
    pa.field("lattice_share", pa.float32()),  # vertices with >= 2 raw coords on a regular grid
    pa.field("decimation_residual", pa.float32()),  # mean error after decimation / bbox diag
    pa.field("nonmanifold_vertices", pa.int32()),  # pymeshlab; -1 when not measured
    pa.field("genus", pa.int32()),  # pymeshlab (-1: not a closed 2-manifold or not measured)
    pa.field("holes", pa.int32()),  # pymeshlab (-1: not a 2-manifold or not measured)
    pa.field("refused_references", pa.int32()),  # references outside the folder not read
    *QUALITY_FIELDS,
]
METRIC_NAMES = [f.name for f in METRIC_FIELDS]
#: provenance columns after the metrics
SOURCE_FIELDS = [
    pa.field("file_sha256", pa.string()),  # sha256 of the input file's bytes
    pa.field("review", pa.string()),  # "keep": a curator kept the file (ingest --overrides)
    pa.field("review_overrode", pa.string()),  # the filter reason that keep overrode, or ""
]
#: the near-duplicate group: the uid of the row's group's representative (its own uid when it
#: has no near-duplicate); last, and only where the run grouped (``[neardup] mode`` not "off")
GROUP_FIELD = pa.field("group", pa.string())
#: the columns of a meshes-dataset shard: MESH_FIELDS, the metrics, provenance, the group
MESHES_SCHEMA = pa.schema(MESH_FIELDS + METRIC_FIELDS + SOURCE_FIELDS + [GROUP_FIELD])

#: columns of a training-dataset row
TRAIN_FIELDS = [
    pa.field("uid", pa.string()),
    pa.field("source", pa.string()),
    pa.field("root", pa.int32()),  # index into the meshes dataset's manifest inputs
    pa.field("tokens", pa.list_(pa.int16())),  # BPT ids < 5120 fit int16
    pa.field("num_tokens", pa.int32()),
    pa.field("num_faces", pa.int32()),
    pa.field("num_vertices", pa.int32()),
    pa.field("ratio", pa.float32()),  # num_tokens / (9 * num_faces)
    pa.field("quality", pa.float32()),  # the meshes row's quality score (NaN: not measured)
    pa.field("vertices", TRIPLE_I16),
    pa.field("faces", TRIPLE_I32),
    pa.field("points", TRIPLE_F16),  # (N, 3) surface points in [-1, 1]
    pa.field("normals", TRIPLE_F16),  # (N, 3) unit face normals of the points
]  # then GROUP_FIELD, where the meshes dataset has it (grouped_schema)
TRAIN_SCHEMA = pa.schema(TRAIN_FIELDS)


def grouped_schema(schema: pa.Schema, grouped: bool) -> pa.Schema:
    """``schema`` (:data:`MESHES_SCHEMA` or :data:`TRAIN_SCHEMA`) with the ``group`` column
    last, or without it: a run that does not group (``[neardup] mode = "off"``, the reference
    preset) writes the columns of a bptdata before near-duplicates, byte for byte."""
    at = schema.get_field_index(GROUP_FIELD.name)
    if grouped:
        return schema if at >= 0 else schema.append(GROUP_FIELD)
    return schema if at < 0 else schema.remove(at)


REJECT_SCHEMA = pa.schema(
    [
        pa.field("source", pa.string()),
        pa.field("root", pa.int32()),  # as in the rows: which input root ``source`` is under
        pa.field("stage", pa.string()),  # discover, load, quantize, filter, dedup, tokenize
        pa.field("reason", pa.string()),  # short code, e.g. too_long, duplicate, load_error
        pa.field("detail", pa.string()),  # human-readable specifics
        pa.field("metrics", pa.string()),  # JSON object of what was measured, "{}" if nothing
    ]
)


def mesh_uid(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Hash of the canonical quantized mesh: blake2b-128 of its int16 vertices and int32 faces.

    Parameters
    ----------
    vertices : (V, 3) int
    faces : (F, 3) int
    """
    h = hashlib.blake2b(digest_size=16)
    v = np.ascontiguousarray(vertices, dtype="<i2")
    f = np.ascontiguousarray(faces, dtype="<i4")
    h.update(np.array([len(v), len(f)], dtype="<i8").tobytes())
    h.update(v.tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


def triples_column(arrays: list[np.ndarray], type_: pa.DataType) -> pa.Array:
    """A column of (N_i, 3) arrays as ``list<fixed_size_list<.., 3>>``, built without Python loops."""
    value_type = type_.value_type.value_type
    np_type = value_type.to_pandas_dtype()
    lengths = np.array([len(a) for a in arrays], dtype=np.int32)
    offsets = np.zeros(len(arrays) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = (
        np.concatenate([np.asarray(a, dtype=np_type).reshape(-1) for a in arrays])
        if arrays
        else np.zeros(0, np_type)
    )
    inner = pa.FixedSizeListArray.from_arrays(pa.array(flat, type=value_type), 3)
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=type_)


def column_to_arrays(column: pa.ChunkedArray | pa.Array, dtype=None) -> list[np.ndarray]:
    """Inverse of :func:`triples_column`: a nested-triples column to a list of (N_i, 3) arrays."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    # ``offsets`` honour a slice of the column; ``values`` is the whole child array
    offsets = column.offsets.to_numpy()
    flat = column.values.flatten().to_numpy(zero_copy_only=False).reshape(-1, 3)
    if dtype is not None:
        flat = flat.astype(dtype, copy=False)
    return [flat[offsets[i] : offsets[i + 1]] for i in range(len(offsets) - 1)]
