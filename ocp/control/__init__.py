"""Controllers: the controller interface and the one closed-loop driver, the PI cascades as controllers, the
Ipopt NMPC, the real-time-iteration NMPC (the sub-package :mod:`ocp.control.rti`) and the causal
grid-voltage predictor the NMPCs share.
"""

from ocp.runtime.exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
