"""The scenario families of the compare suite.

The paper's test profile and held-out phase-C faults, and the families it did
not try: symmetric sags, two-phase faults, load-torque steps during a fault,
model mismatch (C or L off in the plant, not in the controllers' model), and
the fault families a drive meets (issue 16): single-phase faults on phase A
and B, faults starting at other angles of the grid period, faults at partial
load (starting in that load's steady state) and held-out draws of the robust
set (every kind, angle and load; :func:`ocp.model.scenarios.fault_set`), and a healthy
grid (no fault; voltage and frequency off nominal, harmonics, R and L off the model's)
where a plug-in must stay silent (issue 22).
A selection is written ``FAMILY`` or ``FAMILY:I-J`` / ``FAMILY:I,J,...``
(indices within the family, e.g. ``heldout:0-9``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ocp.model.params import Config, ConfigError
from ocp.model.scenarios import Fault, LoadStep, Profile, fault_set, phase_drop, test_profile

__all__ = ["Scenario", "FAMILIES", "family", "select", "FIRST_FAULT_RECOVERY", "REALTIME_SCENARIO"]

#: steps kept after the first fault of the test profile in ``test_first`` (190 ms)
FIRST_FAULT_RECOVERY = 760
#: the scenario on which the real-time NMPC's computation time is judged (the claims; the suite times its
#: whole step in a C program there)
REALTIME_SCENARIO = "test_first"
SYMMETRIC_DEPTHS = (0.2, 0.5, 0.8)
TWO_PHASE_DEPTHS = (0.3, 0.6, 0.9)
#: load torque during the fault, per unit of tau_max (nominal is 0.95; 1.05 is the torque limit)
LOAD_FRACTIONS = (0.5, 1.0, 1.05)
#: plant parameters off by +-20 %, the controllers keep the nominal values
MISMATCH = (("C", 0.8), ("C", 1.2), ("L", 0.8), ("L", 1.2))
#: depths of the phase_a / phase_b families, each at the start shifts of PHASE_SHIFTS
PHASE_DEPTHS = (0.3, 0.6, 1.0)
#: fault start shifts (steps after scenarios.fault_start) of the phase_a / phase_b families
PHASE_SHIFTS = (0, 27, 53)
#: start shifts of the angle family, per unit of the grid period (Delta = 1 on phase C)
ANGLE_FRACTIONS = (0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875)
#: loads of the partial_load family, per unit of tau_max, each with a Delta = 1 and a Delta = 0.5 phase-C fault
PARTIAL_LOADS = (0.3, 0.5, 0.7, 1.0)
PARTIAL_DEPTHS = (0.5, 1.0)
#: draws of the robust held-out set in the robust family
N_ROBUST = 20
#: the healthy family (no fault): grid voltage, per unit of the model's V_g
HEALTHY_VOLTAGES = (0.90, 0.95, 1.05, 1.10)
#: grid frequency, per unit of the model's f_grid
HEALTHY_FREQUENCIES = (0.995, 1.005)
#: 5th and 7th harmonic of the grid voltage, per unit of the fundamental
HEALTHY_HARMONICS = ((5, 0.03), (7, 0.02))
#: grid resistance and inductance of the plant off the model's
HEALTHY_MISMATCH = (("R", 0.5), ("R", 1.5), ("L", 0.8), ("L", 1.2))
#: all of it at once: a weak grid a little low and fast, with harmonics
HEALTHY_COMBINED = (("V_g", 0.95), ("f_grid", 1.005), ("R", 1.5), ("L", 1.2))
FAMILIES = ("test", "test_first", "heldout", "symmetric", "two_phase", "load", "mismatch", "phase_a", "phase_b",
            "angle", "partial_load", "robust", "healthy")


@dataclass(frozen=True)
class Scenario:
    """A profile, the family it belongs to, and the plant's deviation from the model.

    ``plant`` holds ``(drive field, factor)`` pairs applied to the plant only.
    """

    name: str
    family: str
    profile: Profile
    plant: tuple[tuple[str, float], ...] = ()

    def plant_cfg(self, cfg: Config) -> Config | None:
        """The drive the controller acts on, or None when it is the model itself."""
        if not self.plant:
            return None
        drive = dataclasses.replace(cfg.drive, **{k: getattr(cfg.drive, k) * f for k, f in self.plant})
        return cfg.replace(drive=drive)

    @property
    def fault(self) -> tuple[int, int] | None:
        """``(start, end)`` of the first fault (the window of the spectrum)."""
        f = self.profile.faults
        return (f[0].start, f[0].end) if f else None

    @property
    def settled_after(self) -> int:
        """Step at which the last event ends (where the residual to the base starts to count)."""
        return max((ev.end for ev in (*self.profile.faults, *self.profile.loads)), default=0)

    def describe(self) -> str:
        """One line for the report."""
        parts = [f"{f.kind} Delta={f.depth:.2f} steps [{f.start}, {f.end})" for f in self.profile.faults]
        if self.profile.load is not None:
            parts.append(f"load {self.profile.load:.2f} tau_max")
        parts += [f"load {ls.fraction:.2f} tau_max steps [{ls.start}, {ls.end})" for ls in self.profile.loads]
        parts += [f"harmonic {k} {a:g} per unit" for k, a in self.profile.harmonics]
        parts += [f"plant {k} x{fac:g}" for k, fac in self.plant]
        return f"{self.profile.steps} steps; " + "; ".join(parts)


def _standard_fault(cfg: Config) -> tuple[int, int]:
    s = cfg.scenarios
    return s.fault_start, s.fault_start + s.fault_length


def family(cfg: Config, name: str) -> list[Scenario]:
    """All scenarios of one family, in a fixed order."""
    s = cfg.scenarios
    start, end = _standard_fault(cfg)
    if name == "test":
        return [Scenario("test", name, test_profile(cfg))]
    if name == "test_first":
        first = test_profile(cfg).faults[0]
        steps = min(first.end + FIRST_FAULT_RECOVERY, s.test_steps)
        return [Scenario("test_first", name, Profile(steps, (first,), name="test_first"))]
    if name == "heldout":
        return [Scenario(p.name, name, p) for p in fault_set(cfg, "heldout")]
    if name in ("symmetric", "two_phase"):
        depths = SYMMETRIC_DEPTHS if name == "symmetric" else TWO_PHASE_DEPTHS
        return [Scenario(f"{name}_{d:.2f}", name, phase_drop(s.horizon, start, end, d, name)) for d in depths]
    if name == "load":
        # the load changes a quarter into the fault and returns before it clears
        a, b = start + (end - start) // 4, end - (end - start) // 4
        return [Scenario(f"load_{fr:.2f}", name,
                         Profile(s.horizon, (Fault(start, end, 1.0),), (LoadStep(a, b, fr),), name=f"load_{fr:.2f}"))
                for fr in LOAD_FRACTIONS]
    if name == "mismatch":
        prof = phase_drop(s.horizon, start, end, 1.0)
        return [Scenario(f"mismatch_{k}{(f - 1) * 100:+.0f}", name, prof, ((k, f),)) for k, f in MISMATCH]
    if name in ("phase_a", "phase_b"):
        return [Scenario(f"{name}_{d:.2f}_s{k}", name, phase_drop(s.horizon, start + k, end + k, d, name))
                for d in PHASE_DEPTHS for k in PHASE_SHIFTS]
    if name == "angle":
        period = cfg.drive.steps_per_period
        shifts = [int(round(f * period)) for f in ANGLE_FRACTIONS]
        return [Scenario(f"angle_{k}", name, phase_drop(s.horizon, start + k, end + k, 1.0)) for k in shifts]
    if name == "partial_load":
        return [Scenario(f"partial_load_{ld:.2f}_{d:.2f}", name, phase_drop(s.horizon, start, end, d, load=ld))
                for ld in PARTIAL_LOADS for d in PARTIAL_DEPTHS]
    if name == "robust":
        return [Scenario(p.name, name, p) for p in fault_set(cfg, "robust_heldout")[:N_ROBUST]]
    if name == "healthy":
        return _healthy(s.horizon)
    raise ConfigError(f"unknown scenario family {name!r}; valid: {', '.join(FAMILIES)}")


def _healthy(steps: int) -> list[Scenario]:
    """No fault, nominal load: a grid off its nominal voltage or frequency, with harmonics, or a plant whose R
    or L differ from the model's (what a drive meets in normal operation, where a plug-in must stay silent)."""
    def healthy(name: str, plant: tuple[tuple[str, float], ...], harmonics: tuple[tuple[int, float], ...] = ()
                ) -> Scenario:
        return Scenario(name, "healthy", Profile(steps, name=name, harmonics=harmonics), plant)

    out = [healthy(f"healthy_v{v:.2f}", (("V_g", v),)) for v in HEALTHY_VOLTAGES]
    out += [healthy(f"healthy_f{f:.3f}", (("f_grid", f),)) for f in HEALTHY_FREQUENCIES]
    out.append(healthy("healthy_h5h7", (), HEALTHY_HARMONICS))
    out += [healthy(f"healthy_{k}{(f - 1) * 100:+.0f}", ((k, f),)) for k, f in HEALTHY_MISMATCH]
    out.append(healthy("healthy_combined", HEALTHY_COMBINED, HEALTHY_HARMONICS))
    return out


def _indices(spec: str, n: int) -> list[int]:
    idx: list[int] = []
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        a, b = int(lo), int(hi) if hi else int(lo)
        if a > b:
            raise ConfigError(f"scenario indices {part!r} are reversed: write {b}-{a}")
        if not 0 <= a <= b < n:
            raise ConfigError(f"scenario indices {part!r} are outside 0..{n - 1}")
        idx.extend(range(a, b + 1))
    return idx


def select(cfg: Config, specs: list[str]) -> list[Scenario]:
    """Scenarios named by ``FAMILY`` or ``FAMILY:INDICES`` specs, without duplicates, in order."""
    out: dict[str, Scenario] = {}
    for spec in specs:
        name, _, idx = spec.partition(":")
        members = family(cfg, name)
        try:
            chosen = [members[i] for i in _indices(idx, len(members))] if idx else members
        except ValueError as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"scenario selection {spec!r}: indices must look like 0-9 or 1,4,7") from None
        for sc in chosen:
            out.setdefault(sc.name, sc)
    return list(out.values())
