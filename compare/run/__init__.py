"""What the suite runs and what its run key hashes: the controller registry, the scenario families,
the per-run metrics and the resumable suite.
"""

from ocp.runtime.exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
