"""Builds the optional C fast paths (metadata is in pyproject.toml).

- ``bptdata._bpt`` (bptdata/_bpt.c): the codec's patch aggregation and token emission;
- ``bptdata._mesh`` (bptdata/_mesh.c): ingest's preprocessing and per-mesh metrics, the same
  results as the numpy reference bit for bit; ``-ffp-contract=off`` keeps the compiler from
  fusing multiply-adds (which would round differently from numpy).

Without a C compiler the install still succeeds and bptdata runs its pure-Python/numpy
implementations (same tokens, same rows, slower).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension("bptdata._bpt", ["bptdata/_bpt.c"], optional=True),
        Extension(
            "bptdata._mesh",
            ["bptdata/_mesh.c"],
            optional=True,
            extra_compile_args=["-ffp-contract=off", "-fno-fast-math"],
        ),
    ]
)
