"""The fault families of issue 16: phases A and B, any angle, partial load from its own steady state."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from compare.run.controllers import run_base
from compare.run.scenarios import LOAD_FRACTIONS
from ocp.model.params import ENVELOPE, Config, ConfigError
from ocp.model.scenarios import (FAULT_KINDS, Fault, LoadStep, Profile, disturbance, fault_set, grid_voltage, load_torque,
                           parse_profile, phase_drop)
from ocp.model.steady_state import initial_state, operating_point

CFG = Config()


def test_each_single_phase_fault_removes_its_own_phase() -> None:
    """A phase-k loss takes away the alpha-beta vector of phase k: the missing voltage lies along its axis."""
    p = CFG.drive
    nominal = grid_voltage(phase_drop(200, 50, 150, 0.0), p)
    axes = {"phase_a": 0.0, "phase_b": 2 * math.pi / 3, "phase_c": -2 * math.pi / 3}
    for ph, angle in axes.items():
        missing = nominal - grid_voltage(phase_drop(200, 50, 150, 1.0, ph), p)
        assert np.allclose(missing[:50], 0.0) and np.allclose(missing[150:], 0.0)
        cross = missing[50:150, 0] * math.sin(angle) - missing[50:150, 1] * math.cos(angle)
        assert np.abs(cross).max() < 1e-9 * p.V_g
        assert np.abs(missing[50:150]).max() > 0.5 * p.V_g


def test_partial_load_starts_in_its_own_steady_state() -> None:
    prof = phase_drop(400, 390, 399, 0.0, "phase_a", load=0.4)
    eta0 = initial_state(CFG, prof)
    assert eta0 == pytest.approx(operating_point(CFG, 0.4))
    assert not np.allclose(eta0, operating_point(CFG))
    assert np.all(load_torque(prof, CFG.drive) == pytest.approx(0.4 * CFG.drive.tau_max))
    traj = run_base(CFG, Profile(400, load=0.4), eta0)
    # in its steady state the base loop stays put (to the grid period: compare a period apart)
    per = CFG.drive.steps_per_period
    assert np.abs(traj["eta"][per:] - traj["eta"][:-per]).max() < 1e-6 * np.abs(traj["eta"]).max()
    assert traj["eta"][:, 1] == pytest.approx(CFG.drive.v_ref, rel=1e-6)
    assert operating_point(CFG, CFG.drive.load_fraction) == pytest.approx(operating_point(CFG))
    with pytest.raises(ConfigError, match="load = 2.5"):
        operating_point(CFG, 2.5)


def test_robust_sets_are_seeded_cover_the_kinds_and_leave_the_paper_sets_alone() -> None:
    a, b = fault_set(CFG, "robust"), fault_set(CFG, "robust")
    assert a == b
    held = fault_set(CFG, "robust_heldout")
    assert {(p.faults, p.load) for p in a}.isdisjoint({(p.faults, p.load) for p in held})
    kinds = Counter(p.faults[0].kind for p in a)
    assert set(kinds) == set(FAULT_KINDS) and min(kinds.values()) > 30
    shifts = {p.faults[0].start - CFG.scenarios.fault_start for p in a}
    assert min(shifts) == 0 and max(shifts) == CFG.drive.steps_per_period - 1
    loads = [p.load for p in a]
    assert 0.3 <= min(loads) < 0.35 and 0.95 < max(loads) <= 1.0
    multi = [p.faults[0].depth for p in a if p.faults[0].kind in ("two_phase", "symmetric")]
    assert max(multi) <= CFG.scenarios.robust_multi_depth_max
    # the paper's sets are the ones they were (same draws, phase C, nominal load)
    paper = fault_set(CFG, "train")
    assert all(p.load is None and p.faults[0].kind == "phase_c" and p.faults[0].start == 300 for p in paper)
    cfg = Config.from_dict({"scenarios": {"robust_kinds": "phase_b", "robust_load_min": 0.5,
                                          "robust_load_max": 0.5}})
    assert {(p.faults[0].kind, p.load) for p in fault_set(cfg, "robust")} == {("phase_b", 0.5)}


def test_profile_strings() -> None:
    pr = parse_profile("phase_b:300:1500:0.7:0.6", CFG)
    assert pr.faults == (Fault(300, 1500, 0.7, "phase_b"),) and pr.load == 0.6
    assert parse_profile("phase_a:300:1500:1", CFG).load is None
    assert parse_profile("robust:3", CFG) == fault_set(CFG, "robust")[3]
    assert parse_profile("robust_heldout:0", CFG) == fault_set(CFG, "robust_heldout")[0]
    assert parse_profile("phase_a:300:1500:1:1.05", CFG).load == 1.05  # the load family's overload, as a start
    with pytest.raises(ConfigError, match="load = 2.2"):
        parse_profile("phase_a:300:1500:1:2.2", CFG)
    with pytest.raises(ConfigError, match="phase_a"):
        parse_profile("phase_d:300:1500:1", CFG)


@pytest.mark.parametrize("bad", [{"train_set": "all"}, {"robust_kinds": "phase_d"}, {"robust_kinds": ""},
                                 {"robust_load_min": 0.9, "robust_load_max": 0.5}])
def test_bad_robust_config_is_refused_naming_the_field(bad) -> None:
    with pytest.raises(ConfigError, match="scenarios." + next(iter(bad))):
        Config.from_dict({"scenarios": bad})


def test_disturbance_at_partial_load_has_the_load_outside_the_load_steps() -> None:
    d = disturbance(Profile(10, load=0.5), CFG.drive)
    assert d[:, 0] == pytest.approx(0.5 * CFG.drive.tau_max)


def test_one_load_range_for_profiles_load_steps_and_the_drive() -> None:
    """Every load is refused past the one bound of ocp.model.params.ENVELOPE (load steps may also be negative)."""
    top = ENVELOPE.load_max
    for ok in (0.0, 1.05, top):  # 1.05: the load family's torque-limit load
        assert Profile(10, load=ok).load == ok
        assert Profile(10, loads=(LoadStep(0, 5, ok),)).loads[0].fraction == ok
        assert dataclasses.replace(CFG.drive, load_fraction=ok).load_fraction == ok
    for bad in (top + 0.1, math.nan):
        for make in (lambda: Profile(10, load=bad), lambda: Profile(10, loads=(LoadStep(0, 5, bad),)),
                     lambda: dataclasses.replace(CFG.drive, load_fraction=bad)):
            with pytest.raises(ConfigError, match=f"{top:g}]" if bad > top else "load"):
                make()
    assert max(LOAD_FRACTIONS) <= top


def test_no_steady_state_past_the_torque_limit_is_one_line_within_30_s(tmp_path) -> None:
    """At the torque limit no steady state exists: a bounded Newton fails naming the load, no NaN warnings
    (CasADi's line search went on without end, printing a warning per evaluation)."""
    code = ("from ocp.model.params import Config\nfrom ocp.model.steady_state import operating_point\n"
            "try:\n    operating_point(Config(), load=1.05)\nexcept ValueError as exc:\n    print(exc)\n")
    env = {**os.environ, "AFE_CACHE_DIR": str(tmp_path)}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30, env=env)
    assert res.returncode == 0 and res.stderr == ""
    assert res.stdout.count("\n") == 1 and res.stdout.startswith("no steady state at load 1.05 tau_max")
