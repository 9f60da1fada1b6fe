"""Grid-voltage and load profiles: the paper's faults and further kinds.

A profile is a list of events over a horizon; :func:`disturbance` turns it
into the per-step disturbance ``d = [tau_l, v_a, v_b]`` of shape (T, 3).
Grid voltages are built phase by phase (amplitude ``sqrt(2/3) V_g``, the angles
of paper Section 4) and mapped with the power-invariant Clarke transform. A
fault is active on the half-open step range ``[start, end)``. A profile may
run at a load other than the nominal one (``Profile.load``, per unit of
``tau_max``); its initial state is then that load's steady state
(:func:`ocp.model.steady_state.initial_state`).

Fault sets (:func:`fault_set`): the paper's ``train`` and ``heldout``
(phase-C faults, one start step, full load) and ``robust`` /
``robust_heldout``, drawn from every fault kind of ``scenarios.robust_kinds``,
at any angle of the grid period (the start shifted by 0..steps_per_period-1
steps) and any load in ``[scenarios.robust_load_min, robust_load_max]``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .params import ENVELOPE, Config, ConfigError, DriveParams

__all__ = ["Fault", "LoadStep", "Profile", "clarke", "grid_voltage", "grid_history", "disturbance", "test_profile",
           "fault_set", "balanced", "phase_drop", "FAULT_KINDS", "FAULT_SETS", "SINGLE_PHASE", "parse_profile"]

#: phases scaled by (1 - depth) for each fault kind
FAULT_KINDS = {"phase_a": (0,), "phase_b": (1,), "phase_c": (2,), "two_phase": (1, 2), "symmetric": (0, 1, 2)}
#: the kinds that scale one phase (the others are drawn with depths up to ``scenarios.robust_multi_depth_max``)
SINGLE_PHASE = ("phase_a", "phase_b", "phase_c")
#: the seeded fault sets of :func:`fault_set`
FAULT_SETS = ("train", "heldout", "robust", "robust_heldout")
#: loads of the robust sets are drawn on this grid (per unit of tau_max), so that their steady states cache
LOAD_RESOLUTION = 0.01


def clarke(abc: np.ndarray) -> np.ndarray:
    """Power-invariant Clarke transform, ``(..., 3) -> (..., 2)``."""
    abc = np.asarray(abc, dtype=float)
    k = math.sqrt(2.0 / 3.0)
    a, b, c = abc[..., 0], abc[..., 1], abc[..., 2]
    return np.stack([k * (a - 0.5 * b - 0.5 * c), k * (math.sqrt(3.0) / 2.0) * (b - c)], axis=-1)


@dataclass(frozen=True)
class Fault:
    """Phases of ``kind`` scaled by ``1 - depth`` on steps ``[start, end)``."""

    start: int
    end: int
    depth: float
    kind: str = "phase_c"


@dataclass(frozen=True)
class LoadStep:
    """Load torque set to ``fraction * tau_max`` on steps ``[start, end)``."""

    start: int
    end: int
    fraction: float


@dataclass(frozen=True)
class Profile:
    """A scenario: horizon, faults and load steps.

    ``load`` is the load torque outside the load steps, per unit of
    ``tau_max`` (None: the drive's nominal ``load_fraction``); the profile
    starts in that load's steady state. ``harmonics`` holds ``(order,
    amplitude)`` pairs: a harmonic of that order in every phase of the grid
    voltage over the whole horizon, amplitude per unit of the fundamental
    (order 5 is a negative sequence, 7 a positive one in alpha-beta).
    """

    steps: int
    faults: tuple[Fault, ...] = ()
    loads: tuple[LoadStep, ...] = ()
    name: str = "profile"
    extra: dict = field(default_factory=dict, compare=False, hash=False)
    load: float | None = None
    harmonics: tuple[tuple[int, float], ...] = ()

    def __post_init__(self) -> None:
        for order, amp in self.harmonics:
            if isinstance(order, bool) or not isinstance(order, int) or order < 2:
                raise ConfigError(f"profile {self.name!r}: harmonic order {order!r} is invalid: must be an "
                                  f"integer >= 2")
            if not 0.0 <= amp <= 0.5:  # NaN fails too
                raise ConfigError(f"profile {self.name!r}: harmonic {order} amplitude {amp!r} is invalid: must be "
                                  f"in [0, 0.5] (per unit of the fundamental)")
        if self.steps < 1:
            raise ConfigError(f"profile {self.name!r}: steps = {self.steps} is invalid: must be >= 1")
        # the range of drive.load_fraction; whether a steady state exists at it is operating_point's to say
        if self.load is not None and not (0.0 <= self.load <= ENVELOPE.load_max):  # NaN fails too
            raise ConfigError(f"profile {self.name!r}: load = {self.load} is invalid: must be in "
                              f"[0, {ENVELOPE.load_max:g}] (times the rated torque, as drive.load_fraction, "
                              f"ocp.model.params.ENVELOPE)")
        for ev in (*self.faults, *self.loads):
            if ev.end <= ev.start:
                raise ConfigError(f"profile {self.name!r}: a fault ends (step {ev.end}) before it starts "
                                  f"(step {ev.start})")
            if ev.start < 0 or ev.end > self.steps:
                raise ConfigError(f"profile {self.name!r}: event [{ev.start}, {ev.end}) is outside the "
                                  f"horizon [0, {self.steps})")
        for f in self.faults:
            if not (0.0 <= f.depth <= 1.0) or not math.isfinite(f.depth):
                raise ConfigError(f"profile {self.name!r}: depth Delta = {f.depth} is invalid: must be in [0, 1]")
            if f.kind not in FAULT_KINDS:
                raise ConfigError(f"profile {self.name!r}: unknown fault kind {f.kind!r}; "
                                  f"valid: {', '.join(FAULT_KINDS)}")
        for ld in self.loads:
            if not abs(ld.fraction) <= ENVELOPE.load_max:  # NaN fails too
                raise ConfigError(f"profile {self.name!r}: load fraction {ld.fraction} is invalid: must be in "
                                  f"[-{ENVELOPE.load_max:g}, {ENVELOPE.load_max:g}] (times the rated torque, "
                                  f"ocp.model.params.ENVELOPE)")

    def fault_mask(self) -> np.ndarray:
        """(T,) bool, True where any fault is active."""
        mask = np.zeros(self.steps, dtype=bool)
        for f in self.faults:
            mask[f.start:f.end] = True
        return mask


def grid_voltage(profile: Profile, p: DriveParams, nominal: bool = False, first: int = 0) -> np.ndarray:
    """(T, 2) grid voltage alpha-beta, V, at ``p.V_g`` and ``p.f_grid``; ``nominal=True`` ignores the faults and
    the harmonics (the grid the model expects). ``first``: the step of the first row (a negative one gives the
    grid before the profile starts, where no fault acts)."""
    t = (np.arange(profile.steps) + first) * p.h
    theta = p.w_grid * t
    amp = math.sqrt(2.0 / 3.0) * p.V_g
    scale = np.ones((profile.steps, 3))
    shifts = np.array([0.0, -2 * math.pi / 3, 2 * math.pi / 3])
    wave = np.cos(theta[:, None] + shifts)
    if not nominal:
        for f in profile.faults:
            for ph in FAULT_KINDS[f.kind]:
                scale[max(f.start - first, 0):max(f.end - first, 0), ph] *= 1.0 - f.depth
        for order, a in profile.harmonics:
            wave = wave + a * np.cos(order * (theta[:, None] + shifts))
    return clarke(amp * wave * scale)


def grid_history(profile: Profile, p: DriveParams, n: int) -> np.ndarray:
    """(n, 3) ``[tau_l, v_a, v_b]`` of the ``n`` steps before the profile starts (what a drive measures while it
    synchronises to the grid before it enables its controller): the profile's grid without faults, its load."""
    before = dataclasses.replace(profile, steps=n, faults=(), loads=())
    return np.column_stack([load_torque(before, p), grid_voltage(before, p, first=-n)])


def load_torque(profile: Profile, p: DriveParams) -> np.ndarray:
    """(T,) load torque, N m."""
    tau = np.full(profile.steps, p.tau_l if profile.load is None else profile.load * p.tau_max)
    for ls in profile.loads:
        tau[ls.start:ls.end] = ls.fraction * p.tau_max
    return tau


def disturbance(profile: Profile, p: DriveParams, nominal: bool = False) -> np.ndarray:
    """(T, 3) ``[tau_l, v_a, v_b]``."""
    return np.column_stack([load_torque(profile, p), grid_voltage(profile, p, nominal)])


def balanced(steps: int) -> Profile:
    return Profile(steps, name="balanced")


def phase_drop(steps: int, start: int, end: int, depth: float, kind: str = "phase_c",
               load: float | None = None) -> Profile:
    """One fault of ``kind``; at ``load`` (per unit of tau_max) when given."""
    name = f"{kind}_{depth:.2f}_{start}_{end}" + (f"_load{load:.2f}" if load is not None else "")
    return Profile(steps, (Fault(start, end, depth, kind),), name=name, load=load)


def test_profile(cfg: Config) -> Profile:
    """The paper's test profile: Delta = 1 then Delta = 0.6 (10 000 steps)."""
    s = cfg.scenarios
    return Profile(s.test_steps, (Fault(s.test_fault1_start, s.test_fault1_end, s.test_fault1_depth),
                                  Fault(s.test_fault2_start, s.test_fault2_end, s.test_fault2_depth)),
                   name="test")


def fault_set(cfg: Config, which: str, kind: str = "phase_c") -> list[Profile]:
    """A seeded fault set: ``train`` (300) / ``heldout`` (100), the paper's, or ``robust`` /
    ``robust_heldout`` (the same sizes and seeds, every kind, angle and load).

    Each fault lasts ``fault_length`` plus a jitter uniform in
    ``0..fault_jitter-1`` steps. The paper's sets: ``kind`` faults starting at
    ``fault_start``, ``Delta ~ U(0, 1)``, nominal load. The robust sets draw per
    fault a kind uniformly from ``scenarios.robust_kinds``, a start
    ``fault_start + U{0..steps_per_period-1}`` (any angle of the grid), a depth
    ``U(0, 1)`` (single-phase kinds) or ``U(0, robust_multi_depth_max)``, and a
    load ``U(robust_load_min, robust_load_max)`` rounded to
    :data:`LOAD_RESOLUTION`.
    """
    s = cfg.scenarios
    if which not in FAULT_SETS:
        raise ValueError(f"unknown fault set {which!r}; valid: {', '.join(FAULT_SETS)}")
    held = which.endswith("heldout")
    n, seed = (s.n_heldout, s.heldout_seed) if held else (s.n_train, s.train_seed)
    if held and s.heldout_seed == s.train_seed:
        raise ConfigError("scenarios.heldout_seed must differ from scenarios.train_seed")
    rng = np.random.default_rng(seed)
    jitter = rng.integers(0, s.fault_jitter, size=n)
    depth = rng.uniform(0.0, 1.0, size=n)
    if not which.startswith("robust"):
        return [Profile(s.horizon, (Fault(s.fault_start, s.fault_start + s.fault_length + int(j), float(dl), kind),),
                        name=f"{which}_{i:03d}") for i, (j, dl) in enumerate(zip(jitter, depth))]
    kinds = s.robust_kind_list()
    period = cfg.drive.steps_per_period
    last = s.fault_start + period - 1 + s.fault_length + s.fault_jitter - 1
    if last > s.horizon:
        raise ConfigError(f"scenarios.horizon = {s.horizon} is invalid for the robust sets: the latest fault "
                          f"ends at step {last}")
    # a second stream of the same seed: the paper's draws above stay what they were
    extra = np.random.default_rng([seed, 16])
    kind_idx = extra.integers(0, len(kinds), size=n)
    shift = extra.integers(0, period, size=n)
    load = extra.uniform(s.robust_load_min, s.robust_load_max, size=n)
    out = []
    for i in range(n):
        k = kinds[kind_idx[i]]
        dl = float(depth[i]) if k in SINGLE_PHASE else float(depth[i]) * s.robust_multi_depth_max
        start = s.fault_start + int(shift[i])
        ld = round(round(float(load[i]) / LOAD_RESOLUTION) * LOAD_RESOLUTION, 6)
        out.append(Profile(s.horizon, (Fault(start, start + s.fault_length + int(jitter[i]), dl, k),),
                           name=f"{which}_{i:03d}", load=ld))
    return out


def parse_profile(spec: str, cfg: Config, steps: int | None = None) -> Profile:
    """A profile from its command-line name.

    ``test``; ``balanced``; ``SET:N`` with SET one of :data:`FAULT_SETS` (sample
    N of a seeded set); ``KIND:START:END:DEPTH[:LOAD]`` with KIND one of
    :data:`FAULT_KINDS` and LOAD the load outside the fault per unit of
    ``tau_max`` (default: nominal; the profile starts in that load's steady
    state); ``load:START:END:FRACTION`` (a load-torque step). ``steps`` sets
    the horizon where the profile has none (default: ``scenarios.horizon``).
    """
    parts = spec.split(":")
    horizon = steps if steps is not None else cfg.scenarios.horizon
    try:
        if spec == "test":
            return test_profile(cfg)
        if spec == "balanced":
            return balanced(horizon)
        if parts[0] in FAULT_SETS and len(parts) == 2:
            profiles = fault_set(cfg, parts[0])
            idx = int(parts[1])
            if not 0 <= idx < len(profiles):
                raise ConfigError(f"profile {spec!r}: index {idx} outside 0..{len(profiles) - 1}")
            return profiles[idx]
        if parts[0] in FAULT_KINDS and len(parts) in (4, 5):
            load = float(parts[4]) if len(parts) == 5 else None
            return phase_drop(horizon, int(parts[1]), int(parts[2]), float(parts[3]), parts[0], load)
        if parts[0] == "load" and len(parts) == 4:
            return Profile(horizon, loads=(LoadStep(int(parts[1]), int(parts[2]), float(parts[3])),),
                           name=spec.replace(":", "_"))
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"profile {spec!r}: {exc}") from None
    raise ConfigError(f"unknown profile {spec!r}; valid: test, balanced, {'|'.join(FAULT_SETS)}:N, "
                      f"{'|'.join(FAULT_KINDS)}:START:END:DEPTH[:LOAD], load:START:END:FRACTION")
