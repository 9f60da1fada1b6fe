"""The drive model: parameters, the equations on each backend, the closed loop, the loss, scenarios,
steady states and trajectory metrics.
"""

from ocp.runtime.exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
