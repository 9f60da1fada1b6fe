"""The ``afe`` command-line tool: composes the benchmark (ocp), rPB (rpb) and the suite (compare)."""

from importlib.metadata import version

__version__ = version("afe-rpb")
