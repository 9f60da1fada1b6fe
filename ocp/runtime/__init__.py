"""Infrastructure: C code generation and loading, worker processes, atomic writes, strict JSON,
checked records, lazy package exports and the cache folder.
"""

from ocp.runtime.exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
