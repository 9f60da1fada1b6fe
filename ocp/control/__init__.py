"""Controllers: the PI cascade variants, the Ipopt NMPC, the real-time-iteration NMPC and the causal
grid-voltage predictor they share.

Every name of :data:`__all__` is importable from here; a module is imported when one of its names is first
used, so that importing the package costs nothing and what a cache key hashes stays what is imported.
"""

from ocp.runtime.exports import lazy_exports

#: public name -> the module of this package that defines it
EXPORTS = {
    "TUNED": "cascades",
    "TUNED_FF": "cascades",
    "GAIN_SECTIONS": "cascades",
    "gains_file": "cascades",
    "cascade_function": "cascades",
    "Cascade": "cascades",
    "make_base": "cascades",
    "make_pi_tuned": "cascades",
    "make_pi_ff": "cascades",
    "make_pi_tuned_ff": "cascades",
    "PROGRAM_RUNS": "driver",
    "plant_of": "driver",
    "run": "driver",
    "NS": "grid_predictor",
    "SequenceEstimator": "grid_predictor",
    "held_sequences": "grid_predictor",
    "predict": "grid_predictor",
    "predicted_step": "grid_predictor",
    "sequence_estimates": "grid_predictor",
    "prediction_errors": "grid_predictor",
    "EVENT_TOL": "grid_predictor",
    "Mpc": "mpc",
    "make_mpc": "mpc",
    "make_mpc_oracle": "mpc",
    "RtiFunctions": "mpc_rti",
    "rti_functions": "mpc_rti",
    "Rti": "mpc_rti",
    "make_mpc_rti": "mpc_rti",
    "make_mpc_rti_oracle": "mpc_rti",
    "Controller": "protocol",
    "SplitController": "protocol",
    "Program": "protocol",
    "Trajectory": "protocol",
}
__all__ = [*EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
