"""The scenario families of the compare suite."""

from __future__ import annotations

import numpy as np
import pytest

from compare.run.scenarios import FAMILIES, FIRST_FAULT_RECOVERY, family, select
from ocp.model.params import Config, ConfigError
from ocp.model import scenarios as ocp_scenarios

CFG = Config()


def test_families_follow_the_config_and_every_scenario_but_the_healthy_has_a_fault_inside_it() -> None:
    small = Config.from_dict({"scenarios": {"n_heldout": 7}})
    assert [s.profile for s in family(small, "heldout")] == ocp_scenarios.fault_set(small, "heldout")
    names = []
    for f in FAMILIES:
        scenarios = family(small, f)
        assert scenarios and all(s.family == f for s in scenarios), f
        for s in scenarios:
            if f == "healthy":
                assert s.fault is None and not s.profile.loads, s.name
                continue
            start, end = s.fault
            assert 0 < start < end <= s.settled_after < s.profile.steps, s.name
        names += [s.name for s in scenarios]
    assert len(names) == len(set(names))


def test_the_healthy_family_is_off_nominal_but_not_faulted() -> None:
    """Voltage 0.90-1.10, frequency +-0.5 %, a 5th and 7th harmonic, R and L off: each one alone, then all."""
    scs = {s.name: s for s in family(CFG, "healthy")}
    d = CFG.drive
    for v in (0.90, 0.95, 1.05, 1.10):
        plant = scs[f"healthy_v{v:.2f}"].plant_cfg(CFG)
        assert plant.drive.V_g == pytest.approx(v * d.V_g) and plant.controller == CFG.controller
        grid = ocp_scenarios.disturbance(scs[f"healthy_v{v:.2f}"].profile, plant.drive)[:, 1:]
        assert np.hypot(grid[:, 0], grid[:, 1]) == pytest.approx(v * d.V_g)
    assert scs["healthy_f1.005"].plant_cfg(CFG).drive.f_grid == pytest.approx(1.005 * d.f_grid)
    grid = ocp_scenarios.disturbance(scs["healthy_h5h7"].profile, d)[:, 1:]
    nominal = ocp_scenarios.disturbance(scs["healthy_h5h7"].profile, d, nominal=True)[:, 1:]
    ripple = np.hypot(grid[:, 0], grid[:, 1]) / d.V_g
    assert 0.9 < ripple.min() < 0.96 and 1.04 < ripple.max() < 1.06  # 3 % + 2 %, beating at 6 f
    assert np.hypot(nominal[:, 0], nominal[:, 1]) == pytest.approx(d.V_g)  # the model's grid has none
    assert {k for s in scs.values() for k, _ in s.plant} == {"V_g", "f_grid", "R", "L"}


def test_a_bad_harmonic_is_named() -> None:
    with pytest.raises(ConfigError, match="harmonic order 1 is invalid"):
        ocp_scenarios.Profile(10, harmonics=((1, 0.1),))
    with pytest.raises(ConfigError, match="harmonic 5 amplitude 0.9 is invalid"):
        ocp_scenarios.Profile(10, harmonics=((5, 0.9),))


def test_family_sizes() -> None:
    sizes = {f: len(family(CFG, f)) for f in FAMILIES}
    assert sizes == {"test": 1, "test_first": 1, "heldout": CFG.scenarios.n_heldout, "symmetric": 3,
                     "two_phase": 3, "load": 3, "mismatch": 4, "phase_a": 9, "phase_b": 9, "angle": 7,
                     "partial_load": 8, "robust": 20, "healthy": 12}


def test_test_first_is_the_first_fault_and_its_recovery() -> None:
    (sc,) = family(CFG, "test_first")
    first = ocp_scenarios.test_profile(CFG).faults[0]
    assert sc.profile.faults == (first,)
    assert sc.profile.steps == first.end + FIRST_FAULT_RECOVERY
    assert sc.fault == (first.start, first.end) and sc.settled_after == first.end


def test_kinds_load_steps_and_mismatch() -> None:
    assert {f.kind for s in family(CFG, "symmetric") for f in s.profile.faults} == {"symmetric"}
    assert {f.kind for s in family(CFG, "two_phase") for f in s.profile.faults} == {"two_phase"}
    for s in family(CFG, "load"):
        (f,), (ls,) = s.profile.faults, s.profile.loads
        assert f.start < ls.start < ls.end < f.end   # the load changes during the fault
        assert s.plant_cfg(CFG) is None
    c_up = next(s for s in family(CFG, "mismatch") if s.name == "mismatch_C+20")
    plant = c_up.plant_cfg(CFG)
    assert plant.drive.C == pytest.approx(1.2 * CFG.drive.C)
    assert plant.drive.L == CFG.drive.L and plant.controller == CFG.controller


def test_select_indices_and_order() -> None:
    names = [s.name for s in select(CFG, ["heldout:0-2", "test", "heldout:1,5"])]
    assert names == ["heldout_000", "heldout_001", "heldout_002", "test", "heldout_005"]


@pytest.mark.parametrize("spec", ["nope", "heldout:100", "heldout:a-b", "heldout:3-1"])
def test_select_rejects_bad_specs(spec: str) -> None:
    with pytest.raises(ConfigError):
        select(CFG, [spec])


def test_issue16_families_cover_phases_angles_and_loads() -> None:
    period = CFG.drive.steps_per_period
    for ph in ("phase_a", "phase_b"):
        assert {f.kind for s in family(CFG, ph) for f in s.profile.faults} == {ph}
    starts = {s.profile.faults[0].start - CFG.scenarios.fault_start for s in family(CFG, "angle")}
    assert len(starts) == 7 and all(0 < k < period for k in starts)  # seven other angles of the period
    loads = {s.profile.load for s in family(CFG, "partial_load")}
    assert loads == {0.3, 0.5, 0.7, 1.0}
    robust = family(CFG, "robust")
    train_names = {(p.faults, p.load) for p in ocp_scenarios.fault_set(CFG, "robust")}
    assert not any((s.profile.faults, s.profile.load) in train_names for s in robust)  # held-out draws
    assert "load 0.30 tau_max" in family(CFG, "partial_load")[0].describe()
