"""The offline optimal-control problem: the Ipopt NLP over a fault and the bounds it gives.
"""

from ocp.runtime.exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
