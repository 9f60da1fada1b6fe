"""The ``afe`` command-line tool: composes the benchmark (ocp), rPB (rpb) and the suite (compare)."""

__version__ = "0.1.0"
