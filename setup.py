"""Builds the optional C fast paths (metadata is in pyproject.toml).

- ``bptdata._bpt`` (bptdata/_bpt.c): the codec's patch aggregation and token emission;
- ``bptdata._mesh`` (bptdata/_mesh.c): ingest's preprocessing and per-mesh metrics, the same
  results as the numpy reference bit for bit; ``-ffp-contract=off`` keeps the compiler from
  fusing multiply-adds (which would round differently from numpy);
- ``bptdata._quality`` (bptdata/_quality.c): the quality measures of bptdata.quality, likewise;
- ``bptdata._neardup`` (bptdata/_neardup.c): near-duplicate signatures and the exact check of
  bptdata.neardup, likewise.

Without a C compiler the install still succeeds and bptdata runs its pure-Python/numpy
implementations (same tokens, same rows, slower).

The ingest presets stay in the top-level ``pipelines/`` folder and ship inside the package as
``bptdata.pipelines`` (read with importlib.resources), as do the training configs and the review
page's assets (``bptdata/review/static``).
"""

from setuptools import Extension, find_packages, setup

setup(
    packages=[*find_packages(include=["bptdata", "bptdata.*"]), "bptdata.pipelines"],
    package_dir={"bptdata.pipelines": "pipelines"},
    package_data={
        "bptdata": ["quality_model.json"],
        "bptdata.train": ["configs/*.toml"],
        "bptdata.pipelines": ["*.toml"],
        # the review page and its WebGL viewer: served from the package, never from a CDN
        "bptdata.review": ["static/*.html", "static/*.js", "static/*.css"],
    },
    ext_modules=[
        Extension("bptdata._bpt", ["bptdata/_bpt.c"], optional=True),
        Extension(
            "bptdata._mesh",
            ["bptdata/_mesh.c"],
            optional=True,
            extra_compile_args=["-ffp-contract=off", "-fno-fast-math"],
        ),
        Extension(
            "bptdata._quality",
            ["bptdata/_quality.c"],
            optional=True,
            extra_compile_args=["-ffp-contract=off", "-fno-fast-math"],
        ),
        Extension(
            "bptdata._neardup",
            ["bptdata/_neardup.c"],
            optional=True,
            extra_compile_args=["-ffp-contract=off", "-fno-fast-math"],
        ),
    ],
)
