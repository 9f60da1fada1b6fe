"""The offline optimal-control problem: the Ipopt NLP over a fault and the bounds it gives.

Every name of :data:`__all__` is importable from here; a module is imported when one of its names is first
used, so that importing the package costs nothing and what a cache key hashes stays what is imported.
"""

from ocp.runtime.exports import lazy_exports

#: public name -> the module of this package that defines it
EXPORTS = {
    "SOURCES": "bounds",
    "BOUND_MARGIN": "bounds",
    "bound_key": "bounds",
    "fault_windows": "bounds",
    "solve_bound": "bounds",
    "check_bound": "bounds",
    "bound_profiles": "bounds",
    "load_trajectory": "bounds",
    "default_cache": "bounds",
    "timing_summary": "bounds",
    "smooth_ops": "nlp",
    "exact_cost": "nlp",
    "OcpSolution": "nlp",
    "PlantNlp": "nlp",
    "ClosedLoopNlp": "nlp",
    "build_nlp": "nlp",
}
__all__ = [*EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
