"""Analysis and tuning of the PI cascade: linearisation into python-control, gain checks and
optimisation, and trajectory figures.
"""

from ocp.runtime.exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
