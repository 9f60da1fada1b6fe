"""What the suite runs and what its run key hashes: the controller registry, the scenario families,
the per-run metrics and the resumable suite.

Every name of :data:`__all__` is importable from here; a module is imported when one of its names is first
used, so that importing the package costs nothing and what a cache key hashes stays what is imported.

Names that several of its modules define (select) are imported from the module.
"""

from ocp.runtime.exports import lazy_exports

#: public name -> the module of this package that defines it
EXPORTS = {
    "Controller": "controllers",
    "KINDS": "controllers",
    "REGISTRY": "controllers",
    "ROOT": "controllers",
    "register": "controllers",
    "get": "controllers",
    "one": "controllers",
    "realtime_nmpc": "controllers",
    "runner": "controllers",
    "reference": "controllers",
    "bound": "controllers",
    "closed_loop": "controllers",
    "availability": "controllers",
    "run_base": "controllers",
    "PEAKS_HZ": "metrics",
    "TRIP_KEYS": "metrics",
    "protection_trips": "metrics",
    "amplitude_spectrum": "metrics",
    "harmonic_content": "metrics",
    "current_spectrum": "metrics",
    "residual": "metrics",
    "slice_trajectory": "metrics",
    "scenario_metrics": "metrics",
    "modulation_norm": "metrics",
    "Scenario": "scenarios",
    "FAMILIES": "scenarios",
    "family": "scenarios",
    "FIRST_FAULT_RECOVERY": "scenarios",
    "REALTIME_SCENARIO": "scenarios",
    "TRAJ_SCENARIOS": "suite",
    "CORE_FILES": "suite",
    "Task": "suite",
    "run_key": "suite",
    "RunFolder": "suite",
    "run_task": "suite",
    "run_suite": "suite",
}
__all__ = [*EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
