"""Reading mesh files: hardened opens inside an input root, archives, reference resolvers,
header prechecks and :func:`~bptdata.io.load.load_mesh` (trimesh, scenes flattened)."""
