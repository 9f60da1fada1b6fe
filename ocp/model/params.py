"""Parameters of the benchmark: frozen dataclasses, the ``paper`` preset, TOML I/O.

Every number of the model (``docs/model.md``) is a default here and
nowhere else. Each field carries a constraint in its metadata; violating it
raises :class:`ConfigError` naming the field, the value and what is allowed.

Units are SI throughout (s, F, S, H, Ohm, kg m^2, N m, V, A, rad/s).
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ocp.runtime.atomic import atomic_write

__all__ = [
    "ConfigError",
    "Envelope",
    "ENVELOPE",
    "DriveParams",
    "ControllerParams",
    "TuningTargets",
    "LossParams",
    "ScenarioParams",
    "RenParams",
    "TrainParams",
    "OcpParams",
    "MpcParams",
    "PredictorParams",
    "ProtectionParams",
    "Config",
    "load_config",
    "save_config",
    "config_hash",
]


class ConfigError(ValueError):
    """A configuration value or key is not allowed."""


def _f(default: Any, rule: str, doc: str = "") -> Any:
    """A dataclass field with a validation ``rule``.

    Rules: ``pos`` (> 0), ``neg`` (< 0), ``nonneg`` (>= 0), ``unit`` (in [0, 1]),
    ``posint`` (integer >= 1), ``nonnegint`` (integer >= 0), ``any`` (finite), ``str``, ``bool``.
    """
    return field(default=default, metadata={"rule": rule, "doc": doc})


_RULES = {
    "pos": (lambda v: v > 0, "> 0"),
    "neg": (lambda v: v < 0, "< 0 (the gain rules of docs/model.md give negative gains here)"),
    "posgain": (lambda v: v > 0, "> 0 (the gain rules of docs/model.md give positive gains here)"),
    "nonneg": (lambda v: v >= 0, ">= 0"),
    "unit": (lambda v: 0 <= v <= 1, "in [0, 1]"),
    "any": (lambda v: True, "a finite number"),
}


def _validate(obj: Any, section: str) -> None:
    for f in fields(obj):
        rule = f.metadata.get("rule", "any")
        value = getattr(obj, f.name)
        name = f"{section}.{f.name}"
        if rule in ("posint", "nonnegint"):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{name} = {value!r} is invalid: must be an integer")
            low = 1 if rule == "posint" else 0
            if value < low:
                raise ConfigError(f"{name} = {value!r} is invalid: must be an integer >= {low}")
            continue
        if rule == "bool":
            if not isinstance(value, bool):
                raise ConfigError(f"{name} = {value!r} is invalid: must be true or false")
            continue
        if rule == "str":
            if not isinstance(value, str):
                raise ConfigError(f"{name} = {value!r} is invalid: must be a string")
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} = {value!r} is invalid: must be a number")
        if not math.isfinite(value):
            raise ConfigError(f"{name} = {value!r} is invalid: must be finite (not NaN or infinity)")
        check, allowed = _RULES[rule]
        if not check(value):
            raise ConfigError(f"{name} = {value!r} is invalid: must be {allowed}")


class _Section:
    """Validation on construction, shared by all parameter sections."""

    _section = ""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.metadata.get("rule", "any") not in ("posint", "nonnegint", "str") and isinstance(value, int) \
                    and not isinstance(value, bool):
                object.__setattr__(self, f.name, float(value))
        _validate(self, self._section)
        self._check()

    def _check(self) -> None:
        """Cross-field checks of a section."""


@dataclass(frozen=True)
class Envelope:
    """Where the drive's states and inputs can physically be, per unit of the ratings.

    A simulated state outside it is a diverged run, never a result
    (:func:`ocp.model.closed_loop.check_envelope`); a load or a step outside it is refused when the
    configuration or the profile is read.
    """

    v_dc_max: float = 3.0   # v_dc in [0, v_dc_max v_ref]: below 0 the converter's diodes conduct
    i_g_max: float = 10.0   # |i_g| <= i_g_max i_max
    w_max: float = 3.0      # |w| <= w_max w_ref
    load_max: float = 2.0   # |load torque| <= load_max tau_max (drive.load_fraction, load steps of a profile)
    steps_per_period_min: int = 10  # h <= 1 / (steps_per_period_min f_grid): the step must resolve the grid voltage


#: the envelope of every run
ENVELOPE = Envelope()


@dataclass(frozen=True)
class DriveParams(_Section):
    """The drive of paper eq. (1) and its references and constraints."""

    _section = "drive"
    h: float = _f(2.5e-4, "pos", "step, s")
    C: float = _f(4.0e-3, "pos", "DC-link capacitance, F")
    G: float = _f(1.0e-4, "nonneg", "DC-link parallel conductance, S")
    L: float = _f(9.6544e-4, "pos", "grid inductance per axis, H")
    R: float = _f(1.9211e-2, "nonneg", "grid resistance per axis, Ohm")
    M: float = _f(23364.0, "pos", "shaft inertia, kg m^2")
    D: float = _f(1.0e-4, "nonneg", "viscous damping, N m s")
    tau_max: float = _f(46691.0, "pos", "rated torque, N m")
    load_fraction: float = _f(0.95, "nonneg", "load torque as a fraction of tau_max")
    V_g: float = _f(3150.0, "pos", "nominal grid-voltage norm, V")
    f_grid: float = _f(50.0, "pos", "grid frequency, Hz")
    i_max: float = _f(2222.2, "pos", "grid-current norm limit, A")
    v_ref: float = _f(5000.0, "pos", "DC-link reference, V")
    w_ref: float = _f(125.66, "pos", "speed reference, rad/s")
    Q_ref: float = _f(0.0, "any", "reactive-power reference, var")
    band: float = _f(0.025, "unit", "half-width of the v_dc band, per unit of v_ref")
    v_low: float = _f(4800.0, "pos", "the paper's deep-sag line of v_dc (metric time_below_v_low, figures), V")
    m_max: float = _f(1.0 / math.sqrt(2.0), "pos", "modulation-vector norm limit")

    def _check(self) -> None:
        e = ENVELOPE
        h_max = 1.0 / (e.steps_per_period_min * self.f_grid)
        if self.h > h_max:
            raise ConfigError(f"drive.h = {self.h!r} is invalid: must be <= {h_max:g} s = 1/({e.steps_per_period_min} "
                              f"f_grid): the step must resolve the grid voltage (ocp.model.params.ENVELOPE)")
        if self.load_fraction > e.load_max:
            raise ConfigError(f"drive.load_fraction = {self.load_fraction!r} is invalid: must be in [0, "
                              f"{e.load_max:g}] (times the rated torque, ocp.model.params.ENVELOPE)")
        if self.m_max * self.v_ref <= self.V_g:
            raise ConfigError(f"drive.v_ref = {self.v_ref!r} is invalid: the converter cannot reach the grid voltage "
                              f"(m_max v_ref = {self.m_max * self.v_ref:.4g} V must exceed V_g = {self.V_g:.4g} V)")

    @property
    def tau_l(self) -> float:
        """Nominal load torque, N m."""
        return self.load_fraction * self.tau_max

    @property
    def v_min(self) -> float:
        return (1.0 - self.band) * self.v_ref

    @property
    def v_max(self) -> float:
        return (1.0 + self.band) * self.v_ref

    @property
    def w_grid(self) -> float:
        """Grid angular frequency ``2 pi f_grid``, rad/s."""
        return 2 * math.pi * self.f_grid

    @property
    def steps_per_period(self) -> int:
        """Steps in one grid period (80 in the preset)."""
        return int(round(1.0 / (self.f_grid * self.h)))


@dataclass(frozen=True)
class ControllerParams(_Section):
    """Gains and limits of the PI cascade (``docs/model.md``, 'The base controller')."""

    _section = "controller"
    K_Pw: float = _f(3.4779e4, "posgain", "speed P gain, N m s/rad")
    K_Iw: float = _f(1.0318e4, "posgain", "speed I gain, N m/rad")
    K_Pv: float = _f(-0.22578, "neg", "DC-link P gain, A/V")
    K_Iv: float = _f(-1.21706, "neg", "DC-link I gain, A/(V s)")
    K_Pi: float = _f(-1.45644, "neg", "current P gain, V/A")
    K_Ii: float = _f(-594.82, "neg", "current I gain, V/(A s)")
    xi_i_max: float = _f(11.89, "pos", "current integrator clamp per axis, A s")
    w_e: float = _f(2 * math.pi * 45.0, "pos", "DC error filter, rad/s")
    w_f: float = _f(2 * math.pi * 450.0, "pos", "feed-forward filter, rad/s")
    p_max_factor: float = _f(6.6 / 7.0, "pos", "P_max = factor |v_g| i_max")
    torque_limit_factor: float = _f(1.05, "pos", "torque limit, per unit of tau_max")
    i_dc_cap_factor: float = _f(1.2 * 3150.0 / 5000.0, "pos", "i_dc cap per unit of i_max")
    R_a: float = _f(0.0, "nonneg", "active-damping resistance, Ohm")
    w_eps: float = _f(1e-3, "pos", "floor of |w| in P_max/|w|, rad/s (avoids 0/0 at standstill)")
    K_ff: float = _f(0.0, "nonneg", "load-power feedforward: share of the present load current tau_m w / v_dc "
                     "not yet passed on by the filtered incremental path, added to the DC-current reference "
                     "(0: the paper, off; 1: in full; ocp.model.pi_cascade)")


@dataclass(frozen=True)
class TuningTargets(_Section):
    """Design targets of the gain rules of ``docs/model.md`` (paper preset)."""

    _section = "tuning"
    current_bw: float = _f(2 * math.pi * 130.0, "pos", "current-loop bandwidth w_d, rad/s")
    current_zeta: float = _f(1.0, "pos", "current-loop damping")
    current_l: float = _f(8.9154e-4, "pos", "design inductance l, H")
    dc_bw: float = _f(17.4432, "pos", "DC-link bandwidth, rad/s")
    dc_zeta: float = _f(1.618, "pos", "DC-link damping")
    speed_bw: float = _f(0.9968, "pos", "speed bandwidth, rad/s")
    speed_zeta: float = _f(1.4, "pos", "speed damping")


@dataclass(frozen=True)
class LossParams(_Section):
    """Weights of the training / OCP loss (``docs/model.md``, 'The loss'), per unit."""

    _section = "loss"
    alpha_nom: float = _f(1.0, "nonneg", "weight of (v_dc - v_ref)^2, per unit")
    alpha_v: float = _f(1.0e4, "nonneg", "weight of the v_dc barrier")
    alpha_i: float = _f(1.0e3, "nonneg", "weight of the |i_g| barrier")


@dataclass(frozen=True)
class ScenarioParams(_Section):
    """The paper's fault sets and test profile (``docs/model.md``, 'Faults and profiles')."""

    _section = "scenarios"
    n_train: int = _f(300, "posint", "faults in the training set")
    n_heldout: int = _f(100, "posint", "faults in the held-out set")
    train_seed: int = _f(0, "nonnegint", "seed of the training set")
    heldout_seed: int = _f(1, "nonnegint", "seed of the held-out set")
    fault_start: int = _f(300, "nonnegint", "fault onset, step")
    fault_length: int = _f(1200, "posint", "fault duration before jitter, steps")
    fault_jitter: int = _f(80, "posint", "end jitter is uniform in 0..jitter-1 steps")
    horizon: int = _f(2000, "posint", "steps per training/held-out sample")
    test_steps: int = _f(10000, "posint", "steps of the test profile")
    test_fault1_start: int = _f(300, "nonnegint", "")
    test_fault1_end: int = _f(2240, "nonnegint", "")
    test_fault1_depth: float = _f(1.0, "unit", "")
    test_fault2_start: int = _f(8060, "nonnegint", "")
    test_fault2_end: int = _f(9660, "nonnegint", "")
    test_fault2_depth: float = _f(0.6, "unit", "")
    sigma_eps: float = _f(1.0, "pos", "rPB window threshold on | |v_g| - V_g |, V")
    train_set: str = _f("paper", "str", "what afe train trains and validates on: 'paper' (the train / heldout "
                        "phase-C sets) or 'robust' (robust / robust_heldout: every kind, angle and load; "
                        "ocp.model.scenarios.fault_set)")
    robust_kinds: str = _f("phase_a,phase_b,phase_c,two_phase,symmetric", "str",
                           "fault kinds of the robust sets, comma-separated, each drawn with equal probability")
    robust_load_min: float = _f(0.3, "unit", "robust sets: lowest load, per unit of tau_max")
    robust_load_max: float = _f(1.0, "unit", "robust sets: highest load, per unit of tau_max")
    robust_multi_depth_max: float = _f(0.8, "unit", "robust sets: deepest two-phase / symmetric fault (a deep "
                                       "symmetric sag leaves no power for any controller to move)")

    def robust_kind_list(self) -> tuple[str, ...]:
        """The kinds of ``robust_kinds``."""
        return tuple(k.strip() for k in self.robust_kinds.split(",") if k.strip())

    def _check(self) -> None:
        if self.train_set not in ("paper", "robust"):
            raise ConfigError(f"scenarios.train_set = {self.train_set!r} is invalid: must be 'paper' or 'robust'")
        valid = ("phase_a", "phase_b", "phase_c", "two_phase", "symmetric")  # ocp.model.scenarios.FAULT_KINDS
        bad = [k for k in self.robust_kind_list() if k not in valid]
        if bad or not self.robust_kind_list():
            raise ConfigError(f"scenarios.robust_kinds = {self.robust_kinds!r} is invalid: must list some of "
                              f"{', '.join(valid)}")
        if self.robust_load_min > self.robust_load_max:
            raise ConfigError(f"scenarios.robust_load_min = {self.robust_load_min} is invalid: must be <= "
                              f"scenarios.robust_load_max = {self.robust_load_max}")
        if self.fault_start + self.fault_length + self.fault_jitter - 1 > self.horizon:
            raise ConfigError(
                f"scenarios.horizon = {self.horizon} is invalid: the longest training fault ends at step "
                f"{self.fault_start + self.fault_length + self.fault_jitter - 1}, outside the horizon")
        for k in (1, 2):
            start = getattr(self, f"test_fault{k}_start")
            end = getattr(self, f"test_fault{k}_end")
            if end <= start:
                raise ConfigError(f"scenarios.test_fault{k}_end = {end} is invalid: the fault ends before it "
                                  f"starts (test_fault{k}_start = {start})")
            if end > self.test_steps:
                raise ConfigError(f"scenarios.test_fault{k}_end = {end} is invalid: outside the horizon "
                                  f"(test_steps = {self.test_steps})")


@dataclass(frozen=True)
class RenParams(_Section):
    """rPB controller dimensions (paper Section 4)."""

    _section = "rpb"
    n_states: int = _f(22, "posint", "REN internal states")
    n_neurons: int = _f(22, "posint", "REN neurons")
    mlp_hidden: int = _f(10, "posint", "MLP hidden width (two hidden layers)")
    eps: float = _f(1e-3, "pos", "H = X'X + eps I")
    init_std: float = _f(0.1, "pos", "std of the initial free parameters")
    hold_max: int = _f(80, "posint", "max steps sigma is held after the fault clears")
    gamma: float = _f(0.0, "nonneg", "0: the contracting REN only (rpb.ren.ContractingREN, the paper); > 0: the "
                      "REN also has this l2 gain bound, |y|_2 <= gamma |u|_2 from zero state (rpb.ren.L2GainREN)")
    inputs: str = _f("alphabeta", "str", "frame of the controller's vector inputs and output: 'alphabeta' (the "
                     "paper's raw signals) or 'dq' (the nominal grid's rotating frame: rotation-equivariant, "
                     "u rotated back; rpb.imc)")
    window: str = _f("paper", "str", "the fault window sigma (rpb.window): 'paper' (open where | |v_g| - V_g | > "
                     "scenarios.sigma_eps, held to the next zero crossing; the REN's inputs are gated) or "
                     "'tolerant' (open on a departure from normal grid operation, see window_band, window_neg, "
                     "window_jump, window_hold; the offset u itself is gated, exactly 0 while it is shut)")
    window_band: float = _f(0.12, "pos", "'tolerant': the window opens where the positive sequence of v_g leaves "
                            "1 +- window_band, per unit of V_g (grid codes allow +-10 % in normal operation)")
    window_neg: float = _f(0.08, "pos", "'tolerant': ... or where the negative sequence of v_g (with the 5th and "
                           "7th harmonics, which the quarter-period estimate puts there) exceeds this, per unit "
                           "of V_g (a single-phase fault of depth Delta gives Delta/3)")
    window_jump: float = _f(0.1, "pos", "'tolerant': ... or where the positive sequence changed by more than this "
                            "within a quarter grid period, per unit of V_g")
    window_hold: int = _f(80, "posint", "'tolerant': steps the window stays open after the last step that opened "
                          "it (hysteresis: no chatter; longer than the quarter period of the sequence estimate)")

    def _check(self) -> None:
        if self.inputs not in ("alphabeta", "dq"):
            raise ConfigError(f"rpb.inputs = {self.inputs!r} is invalid: must be 'alphabeta' or 'dq'")
        if self.window not in ("paper", "tolerant"):
            raise ConfigError(f"rpb.window = {self.window!r} is invalid: must be 'paper' or 'tolerant'")
        if self.window_band >= 1.0:
            raise ConfigError(f"rpb.window_band = {self.window_band!r} is invalid: must be < 1 (per unit of V_g)")


@dataclass(frozen=True)
class TrainParams(_Section):
    """BPTT training of rPB."""

    _section = "train"
    epochs: int = _f(400, "posint", "epochs (the paper: 2600; 400 fit ~35 min on one shared core, rpb/checkpoints)")
    lr: float = _f(1e-3, "pos", "Adam learning rate (at the start with lr_schedule = 'cosine')")
    lr_schedule: str = _f("constant", "str", "'constant' (the paper) or 'cosine': decay from lr to lr_min over "
                          "train.epochs (rpb.train.learning_rate)")
    lr_min: float = _f(1e-5, "nonneg", "learning rate at the end of the cosine decay")
    batch: int = _f(100, "posint", "samples per gradient step (3 Adam steps per epoch over the 300 faults)")
    seed: int = _f(0, "nonnegint", "")
    checkpoint_every: int = _f(1, "posint", "epochs between checkpoints of the training state (last.safetensors, "
                               "for --resume): ~12 ms each against ~4 s per epoch of the defaults")
    n_val: int = _f(20, "posint", "held-out samples used for validation")
    threads: int = _f(1, "posint", "torch intra-op threads")
    unroll: int = _f(4, "posint", "closed-loop steps per compiled call (must divide the horizon, else 1)")
    ren_init: str = _f("random", "str", "how a run from scratch starts the REN: 'random' (every free parameter "
                       "~ rpb.init_std N(0, 1)) or 'slow' (low-pass filters with time constants of ren_tau_min.."
                       "ren_tau_max steps; rpb.ren.ContractingREN, so rpb.gamma = 0 only)")
    ren_tau_min: float = _f(10.0, "pos", "'slow' init: shortest REN time constant, steps")
    ren_tau_max: float = _f(400.0, "pos", "'slow' init: longest REN time constant, steps")
    ren_slow_std: float = _f(2e-3, "pos", "'slow' init: std of the random part of X and Y")
    worse_weight: float = _f(0.0, "nonneg", "weight of the training term relu(l_t - l_t^base): the stage loss by "
                             "which rPB is worse than the base controller alone at step t (0: no such term, the "
                             "paper; rpb.imc.make_step)")
    never_weight: float = _f(0.0, "nonneg", "weight of the never-worse barrier: relu of v_dc below the lowest v_dc "
                             "of the cascade alone on that profile (per unit of v_ref) and of |i_g| above its highest "
                             "(per unit of i_max), squared, at every step (0: no such term; rpb.imc.make_step)")
    never_against: str = _f("own", "str", "the cascade whose extremes the never-worse barrier reads: 'own' (the "
                            "controller section's, the cascade the plug-in is added to) or 'own+paper' (the stricter "
                            "of that one's and the paper's gains', when they differ; rpb.imc.base_reference)")

    def _check(self) -> None:
        if self.lr_schedule not in ("constant", "cosine"):
            raise ConfigError(f"train.lr_schedule = {self.lr_schedule!r} is invalid: must be 'constant' or 'cosine'")
        if self.never_against not in ("own", "own+paper"):
            raise ConfigError(f"train.never_against = {self.never_against!r} is invalid: must be 'own' or "
                              "'own+paper'")
        if self.ren_init not in ("random", "slow"):
            raise ConfigError(f"train.ren_init = {self.ren_init!r} is invalid: must be 'random' or 'slow'")
        if self.ren_tau_min > self.ren_tau_max:
            raise ConfigError(f"train.ren_tau_min = {self.ren_tau_min} is invalid: must be <= train.ren_tau_max "
                              f"= {self.ren_tau_max}")


@dataclass(frozen=True)
class OcpParams(_Section):
    """Offline OCP bounds with Ipopt."""

    _section = "ocp"
    max_iter: int = _f(300, "posint", "")
    tol: float = _f(1e-6, "pos", "Ipopt tolerance")
    smoothing: float = _f(1e-4, "pos", "smoothing of the saturation, per unit")
    u_max: float = _f(1.0, "pos", "bound on |u| components")
    formulation: str = _f("plant", "str", "'plant': exact NLP in the modulation m_g, u unrestricted (the paper's "
                          "interconnection); 'closed_loop': smoothed closed loop in u with the u_max box")
    u_weight: float = _f(1e-6, "nonneg", "'plant' only: default weight of |u|^2 (per unit, summed over steps) of an "
                         "NLP with the cascade states (ocp.optimal.nlp.build_nlp; the bounds solve without them)")
    lead: int = _f(400, "nonnegint", "'plant' only: steps before a fault where its window starts (see ocp.optimal.bounds)")
    window: int = _f(400, "posint", "'plant' only: steps of each window from ocp.lead steps before the first fault "
                     "to the horizon, each solved from the exact replay's state at its start (ocp.optimal.bounds.fault_windows)")

    def _check(self) -> None:
        if self.formulation not in ("plant", "closed_loop"):
            raise ConfigError(f"ocp.formulation = {self.formulation!r} is invalid: must be 'plant' or 'closed_loop'")


@dataclass(frozen=True)
class MpcParams(_Section):
    """Receding-horizon NMPC."""

    _section = "mpc"
    horizon: int = _f(20, "posint", "prediction steps")
    max_iter: int = _f(60, "posint", "Ipopt iterations per step (20 left 183 of the 3000 steps of test_first "
                       "unconverged, 60 leaves 1)")
    u_weight: float = _f(1e-6, "nonneg", "weight of |u|^2 per step (per unit) in the NMPC objective, so that u "
                         "does not drift along the flat directions of the loss")


@dataclass(frozen=True)
class PredictorParams(_Section):
    """Causal grid-voltage predictor of the NMPCs (:mod:`ocp.control.grid_predictor`)."""

    _section = "predictor"
    harmonics: str = _f("5,7", "str", "orders of the grid-voltage harmonics predicted besides the fundamental, "
                        "comma-separated (each as a forwards and a backwards sequence; '': the fundamental only)")
    event_tol: float = _f(1e-2, "pos", "an event (onset, clearance): a measured grid voltage off the one-step "
                          "prediction of a half-period fit by more than this, per unit of the nominal phase "
                          "amplitude (above what a healthy grid's frequency drift leaves in one step)")
    event_tol_refit: float = _f(5e-2, "pos", "the same within a half period of an event, while the harmonics "
                                "carried from before it may be off (a fault scales them)")
    min_fit: int = _f(2, "posint", "fewest samples since an event for a least-squares fit (below: the held vector)")

    def harmonic_orders(self) -> tuple[int, ...]:
        """The orders of :attr:`harmonics`, as integers."""
        return tuple(int(k) for k in self.harmonics.split(",") if k.strip())

    def _check(self) -> None:
        try:
            orders = self.harmonic_orders()
        except ValueError:
            raise ConfigError(f"predictor.harmonics = {self.harmonics!r} is invalid: must be comma-separated "
                              "integers (harmonic orders), e.g. '5,7'") from None
        bad = [k for k in orders if k < 2 or orders.count(k) > 1]
        if bad:
            raise ConfigError(f"predictor.harmonics = {self.harmonics!r} is invalid: orders must be distinct "
                              f"integers >= 2 (got {bad[0]})")
        if self.min_fit < 2:
            raise ConfigError(f"predictor.min_fit = {self.min_fit} is invalid: a fit of two sequences needs >= 2 "
                              "samples")


@dataclass(frozen=True)
class ProtectionParams(_Section):
    """The protection a drive enforces: a state past one of these limits trips the converter.

    Separate from the physical :data:`ENVELOPE` (where a state can be at all; outside it a run is
    diverged, never a result): a run that passes a protection limit is a result, marked as tripped
    with the step and the signal (:func:`compare.run.metrics.protection_trips`), since a real drive would
    have stopped there.
    """

    _section = "protection"
    i_trip: float = _f(1.5, "pos", "overcurrent trip: |i_g| above i_trip drive.i_max, per unit")
    v_dc_trip: float = _f(1.2, "pos", "DC-link overvoltage trip: v_dc above v_dc_trip drive.v_ref, per unit")

    def _check(self) -> None:
        e = ENVELOPE
        if not 1.0 < self.i_trip <= e.i_g_max:
            raise ConfigError(f"protection.i_trip = {self.i_trip!r} is invalid: must be in (1, {e.i_g_max:g}] (above "
                              "the controllers' own limit i_max, within the physical envelope ocp.model.params.ENVELOPE)")
        if self.v_dc_trip > e.v_dc_max:
            raise ConfigError(f"protection.v_dc_trip = {self.v_dc_trip!r} is invalid: must be <= {e.v_dc_max:g} "
                              "(within the physical envelope ocp.model.params.ENVELOPE)")


#: QP solvers of the CasADi wheel that ``mpc-rti`` can use: hpipm on the sparse (stage-structured) QP, the
#: others on the condensed (dense) one
RTI_QP_SOLVERS = ("daqp", "qpoases", "osqp", "proxqp", "piqp", "qrqp", "highs", "hpipm")


@dataclass(frozen=True)
class RtiParams(_Section):
    """Real-time-iteration NMPC (``mpc-rti``, :mod:`ocp.control.rti`)."""

    _section = "rti"
    horizon: int = _f(10, "posint", "prediction steps (multiple shooting)")
    moves: int = _f(10, "posint", "control moves over the horizon (move blocking, ocp.control.rti.qp.block_lengths): "
                    "the first moves // 2 last one step, the others share the rest; >= horizon: one per step")
    terminal_weight: float = _f(0.0, "nonneg", "weight of the terminal cost: the v_dc cost-to-go of the cascade "
                                "alone (u = 0) from the last predicted state, linearised at its steady state "
                                "(discrete Lyapunov equation, ocp.control.rti.qp.terminal_cost); 0: none")
    qp_solver: str = _f("daqp", "str", "QP solver: hpipm on the sparse QP, the others on the condensed one: "
                        + ", ".join(RTI_QP_SOLVERS))
    u_weight: float = _f(1e-4, "nonneg", "weight of |u|^2 per step (per unit) in the objective")
    levenberg: float = _f(3e-4, "nonneg", "weight of |du|^2 per step: Levenberg-Marquardt term of the "
                          "Gauss-Newton Hessian (the change of u per iteration)")
    levenberg_healthy: float = _f(1e-2, "nonneg", "weight of |du|^2 per step, instead of levenberg, on the steps whose "
                                  "sequence estimate shows a healthy grid (positive sequence within "
                                  "rpb.window_band of V_g, negative sequence below rpb.window_neg)")
    i_limit: float = _f(0.93, "pos", "|i_g| limit of the QP, per unit of i_max (linearised; slack-softened; the margin "
                        "absorbs the error of the linearised norm and of the plan at a fault's clearance)")
    m_limit: float = _f(0.995, "pos", "|m_b + u| limit of the QP, per unit of m_max (linearised)")
    i_penalty: float = _f(100.0, "nonneg", "L1 weight of the |i_g| slack (exact penalty) on top of loss.alpha_i")
    trust_i: float = _f(1.2, "pos", "measured |i_g| above trust_i i_max: fallback to u = 0 (the base controller) "
                        "and a cold start, until it is back below trust_release i_max")
    trust_release: float = _f(1.2, "pos", "the fallback of trust_i holds until the measured |i_g| is below "
                              "trust_release i_max (hysteresis; = trust_i: none)")
    u_max: float = _f(10.0, "pos", "bound on |u| components (wide: after a deep fault u cancels the wound-up "
                      "m_b of the cascade, beyond 1)")
    trust_du: float = _f(0.5, "pos", "trust region of the iteration: bound on each component of the QP's step du "
                         "(the change of u from the shifted plan); it keeps the one Gauss-Newton step of a stale "
                         "linearisation, as at a fault's clearance, from jumping to the u_max box")
    refresh: bool = _f(True, "bool", "re-prepare the QP in the feedback phase of the steps after a grid event "
                       "(the causal estimate changed kind: ocp.control.grid_predictor), around the plan's u rolled "
                       "out from the measured state on the new prediction: the QP prepared at the step before "
                       "predicted the old grid")
    codegen: bool = _f(True, "bool", "use generated C (gcc -O3) when a C compiler is present")

    def _check(self) -> None:
        if self.qp_solver not in RTI_QP_SOLVERS:
            raise ConfigError(f"rti.qp_solver = {self.qp_solver!r} is invalid: must be one of "
                              f"{', '.join(RTI_QP_SOLVERS)}")
        if self.qp_solver == "hpipm" and self.moves < self.horizon:
            raise ConfigError(f"rti.moves = {self.moves} is invalid with rti.qp_solver = 'hpipm': its stage-structured "
                              f"QP has one move per step (set rti.moves >= rti.horizon = {self.horizon})")


_SECTIONS: dict[str, type] = {
    "drive": DriveParams,
    "controller": ControllerParams,
    "tuning": TuningTargets,
    "loss": LossParams,
    "scenarios": ScenarioParams,
    "rpb": RenParams,
    "train": TrainParams,
    "ocp": OcpParams,
    "mpc": MpcParams,
    "rti": RtiParams,
    "predictor": PredictorParams,
    "protection": ProtectionParams,
}


@dataclass(frozen=True)
class Config:
    """The whole configuration; ``Config()`` is the ``paper`` preset."""

    drive: DriveParams = field(default_factory=DriveParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    tuning: TuningTargets = field(default_factory=TuningTargets)
    loss: LossParams = field(default_factory=LossParams)
    scenarios: ScenarioParams = field(default_factory=ScenarioParams)
    rpb: RenParams = field(default_factory=RenParams)
    train: TrainParams = field(default_factory=TrainParams)
    ocp: OcpParams = field(default_factory=OcpParams)
    mpc: MpcParams = field(default_factory=MpcParams)
    rti: RtiParams = field(default_factory=RtiParams)
    predictor: PredictorParams = field(default_factory=PredictorParams)
    protection: ProtectionParams = field(default_factory=ProtectionParams)

    def __post_init__(self) -> None:
        p = self.drive
        p_max, p_load = self.controller.p_max_factor * p.V_g * p.i_max, p.tau_l * p.w_ref
        if p_max < p_load:
            raise ConfigError(f"drive.i_max = {p.i_max!r} is invalid: the drive cannot carry its load (power limit "
                              f"p_max_factor V_g i_max = {p_max:.4g} W < tau_l w_ref = {p_load:.4g} W)")
        if self.protection.v_dc_trip <= 1.0 + p.band:
            raise ConfigError(f"protection.v_dc_trip = {self.protection.v_dc_trip!r} is invalid: must be above the top "
                              f"of the v_dc band, 1 + drive.band = {1.0 + p.band:g} (else normal operation trips)")
        if self.train.ren_init == "slow" and self.rpb.gamma > 0:
            raise ConfigError(f"train.ren_init = 'slow' is invalid with rpb.gamma = {self.rpb.gamma}: the slow "
                              "init is defined for the contracting REN only (rpb.gamma = 0)")
        tau, eps = self.train.ren_tau_max, self.rpb.eps
        if math.exp(-1.0 / tau) >= 1.0 - eps:
            raise ConfigError(f"train.ren_tau_max = {tau} is invalid: its pole exp(-1/tau) must be < 1 - rpb.eps "
                              f"= {1.0 - eps} (else H = X'X + eps I has no such X)")

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {name: dataclasses.asdict(getattr(self, name)) for name in _SECTIONS}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        """Build from nested mappings; unknown sections or keys raise with the closest name."""
        sections = {}
        for name, table in data.items():
            if name not in _SECTIONS:
                raise ConfigError(_unknown(name, "section", list(_SECTIONS)))
            if not isinstance(table, dict):
                raise ConfigError(f"[{name}] must be a table of keys, got {table!r}")
            valid = [f.name for f in fields(_SECTIONS[name])]
            for key in table:
                if key not in valid:
                    raise ConfigError(_unknown(f"{name}.{key}", "key", [f"{name}.{v}" for v in valid]))
            sections[name] = _SECTIONS[name](**table)
        return cls(**sections)

    def replace(self, **sections: Any) -> "Config":
        """A copy with some sections replaced, e.g. ``cfg.replace(drive=...)``."""
        return dataclasses.replace(self, **sections)


def _unknown(name: str, kind: str, valid: list[str]) -> str:
    close = difflib.get_close_matches(name, valid, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else f"; valid: {', '.join(valid)}"
    return f"unknown {kind} {name!r}{hint}"


def load_config(path: str | Path | None) -> Config:
    """Read a TOML file over the ``paper`` preset (missing keys keep their default).

    ``None`` returns the preset. Errors name the file.
    """
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except OSError as exc:  # a folder, no permission, ...: a read error, not a write error
        raise ConfigError(f"cannot read config file {str(path)!r}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # a binary file is not UTF-8 text
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {exc}") from None
    try:
        return Config.from_dict(data)
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return json.dumps(v, allow_nan=False)


def dumps_config(cfg: Config, sections: list[str] | None = None) -> str:
    """TOML text of ``cfg`` (all sections, or those named)."""
    lines = []
    for name, table in cfg.to_dict().items():
        if sections is not None and name not in sections:
            continue
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    return "\n".join(lines)


def save_config(cfg: Config, path: str | Path, sections: list[str] | None = None,
                overwrite: bool = False) -> Path:
    """Write ``cfg`` as TOML; refuses to overwrite an existing file unless asked."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (or --force) to replace it")
    return atomic_write(path, lambda tmp: tmp.write_text(dumps_config(cfg, sections)))


def config_hash(cfg: Config, sections: tuple[str, ...] = ("drive", "controller", "loss")) -> str:
    """A short stable hash of some sections (the model a result depends on)."""
    data = {k: v for k, v in cfg.to_dict().items() if k in sections}
    return hashlib.sha256(json.dumps(data, sort_keys=True, allow_nan=False).encode()).hexdigest()[:16]
