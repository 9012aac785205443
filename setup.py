"""Builds the optional C fast path of the codec (bptdata/_bpt.c); metadata is in pyproject.toml.

Without a C compiler the install still succeeds and ``bptdata.codec`` uses its pure-Python
implementation (same tokens, slower).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("bptdata._bpt", ["bptdata/_bpt.c"], optional=True)])
