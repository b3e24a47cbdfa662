"""The one compiled part: the hot paths of the agents and the world in C (swarm/_fast.c).

Everything else about the package is in pyproject.toml. The extension is optional: where it
cannot be built (no C compiler), pip still installs swarm, and the agents and the world run
the same paths in Python (slower; see the README's Performance section)."""

from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "swarm._fast", ["swarm/_fast.c"], optional=True,
    # no fused multiply-add: the law must give the same bits as its Python (tested)
    extra_compile_args=["-O2", "-ffp-contract=off"],
)])
