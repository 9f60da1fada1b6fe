"""Analysis and tuning of the PI cascade: linearisation into python-control, gain checks and
optimisation, and trajectory figures.

Every name of :data:`__all__` is importable from here; a module is imported when one of its names is first
used, so that importing the package costs nothing and what a cache key hashes stays what is imported.
"""

from ocp.runtime.exports import lazy_exports

#: public name -> the module of this package that defines it
EXPORTS = {
    "plot_trajectories": "figures",
    "DQ_STATES": "linearize",
    "DQ_INPUTS": "linearize",
    "DQ_OUTPUTS": "linearize",
    "Linearization": "linearize",
    "equilibrium": "linearize",
    "linearize_dq": "linearize",
    "plant_current_jacobian": "linearize",
    "poincare": "linearize",
    "floquet_check": "linearize",
    "LOOP_GAINS": "pi_optimize",
    "TUNED": "pi_optimize",
    "OptimizeSettings": "pi_optimize",
    "nominal_profile": "pi_optimize",
    "gains_at": "pi_optimize",
    "admissible": "pi_optimize",
    "batch_cost": "pi_optimize",
    "OptimizeResult": "pi_optimize",
    "optimize_gains": "pi_optimize",
    "set_costs": "pi_optimize",
    "margin_rows": "pi_optimize",
    "LOOPS": "tuning",
    "LOOP_STATES": "tuning",
    "gains_from_targets": "tuning",
    "parse_loop_values": "tuning",
    "targets_from_specs": "tuning",
    "loop_models": "tuning",
    "exact_loops": "tuning",
    "loop_figures": "tuning",
    "assign_loops": "tuning",
    "Analysis": "tuning",
    "analyse": "tuning",
    "unstable_loops": "tuning",
    "save_plots": "tuning",
}
__all__ = [*EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
