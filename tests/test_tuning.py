"""Gain rules, exact linearisation, Floquet check, loop margins and ``afe tune``."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from afe.cli import main
from ocp.analysis.linearize import equilibrium, floquet_check, linearize_dq
from ocp.model.params import Config, ControllerParams, load_config
from ocp.model.steady_state import operating_point
from ocp.analysis.tuning import analyse, gains_from_targets, parse_loop_values, targets_from_specs, unstable_loops

GAINS = ("K_Pi", "K_Ii", "xi_i_max", "K_Pv", "K_Iv", "K_Pw", "K_Iw")


@pytest.fixture(scope="module")
def preset() -> Config:
    return Config()


@pytest.fixture(scope="module")
def report(preset: Config) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return analyse(preset).report


def test_gain_rules_reproduce_preset(preset: Config) -> None:
    c = gains_from_targets(preset.tuning, preset.drive, preset.controller)
    for name in GAINS:
        # docs/model.md prints the clamp as 11.89, four digits (the rule gives 11.8877)
        rel = 5e-4 if name == "xi_i_max" else 1e-4
        assert getattr(c, name) == pytest.approx(getattr(preset.controller, name), rel=rel), name


def test_gain_rules_follow_targets(preset: Config) -> None:
    doubled = targets_from_specs(preset.tuning, "current=260Hz", None)
    c = gains_from_targets(doubled, preset.drive, preset.controller)
    assert c.K_Ii == pytest.approx(4 * preset.controller.K_Ii, rel=1e-4)
    assert c.K_Pi == pytest.approx(2 * preset.controller.K_Pi, rel=1e-4)
    assert c.K_Pv == pytest.approx(preset.controller.K_Pv, rel=1e-4)


def test_equilibrium_is_the_operating_point(preset: Config) -> None:
    assert np.allclose(equilibrium(preset), operating_point(preset), rtol=1e-9, atol=1e-6)


def test_linearised_loop_stable_and_floquet_agree(preset: Config) -> None:
    lin = linearize_dq(preset)
    assert np.abs(lin.eigenvalues).max() < 1.0
    check = floquet_check(preset, lin)
    assert check["multiplier_max_abs"] < 1.0
    assert check["eig_match_error"] < 1e-9
    assert check["matrix_error"] < 1e-8
    # sorted moduli agree as well (the assignment above could hide nothing here)
    pw = np.sort(np.abs(lin.eigenvalues) ** 80)[::-1]
    assert np.allclose(check["multipliers_abs"], pw, atol=1e-9)


def test_loops_have_positive_margins_and_match_the_models(report: dict) -> None:
    for loop in ("current", "dc", "speed"):
        for kind in ("model", "exact"):
            m = report["loops"][loop][kind]
            assert m["closed_loop_stable"], (loop, kind)
            assert m["phase_margin_deg"] > 30.0, (loop, kind)
            assert m["gain_margin"] is None or m["gain_margin"] > 2.0, (loop, kind)
        assert report["loops"][loop]["model_pole_mismatch"] < 0.05, loop



def test_exact_poles_are_those_of_the_physics(preset: Config, report: dict) -> None:
    """The exact Jacobians' poles against hand models from the physics and the preset's gains."""
    p, c = preset.drive, preset.controller
    # speed: the PI around the inertia, M s^2 + (D + K_Pw) s + K_Iw = 0
    roots = np.sort(np.abs(np.roots([p.M, p.D + c.K_Pw, c.K_Iw])))
    speed = np.sort([q["wn_rad_s"] for q in report["loops"]["speed"]["exact_poles"]])
    assert np.allclose(speed, roots, rtol=1e-3)
    # current: the PI around R + L s gives L s^2 + (R + |K_Pi|) s + |K_Ii| = 0, natural frequency
    # sqrt(|K_Ii| / L); the cross-coupling w_g L splits the pair around it
    wn = math.sqrt(abs(c.K_Ii) / p.L)
    cur = [q["wn_rad_s"] for q in report["loops"]["current"]["exact_poles"]]
    assert min(cur) < wn < max(cur)
    assert math.sqrt(min(cur) * max(cur)) == pytest.approx(wn, rel=0.05)


def test_destabilising_gain_is_named(preset: Config) -> None:
    # right sign, too large: the Euler current loop needs |K_Pi| h / L < 2
    bad = preset.replace(controller=ControllerParams(K_Pi=-8.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        assert unstable_loops(analyse(bad, floquet=False)) == ["current"]
        bad_dc = preset.replace(controller=ControllerParams(K_Iv=-2000.0))
        assert unstable_loops(analyse(bad_dc, floquet=False)) == ["dc"]


@pytest.mark.parametrize("spec, what, message", [
    ("current130Hz", "bandwidth", "malformed item"),
    ("curent=130Hz", "bandwidth", "unknown loop 'curent'"),
    ("current=130", "bandwidth", "unit Hz or rad/s"),
    ("current=130kHz", "bandwidth", "unit Hz or rad/s"),
    ("current=-5Hz", "bandwidth", "must be finite and > 0"),
    ("dc=1Hz,dc=2Hz", "bandwidth", "given twice"),
    ("speed=fast", "damping", "not a number"),
])
def test_parser_errors(spec: str, what: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_loop_values(spec, what)


def test_parser_units() -> None:
    v = parse_loop_values("current=130Hz, dc=17.4432rad/s,speed=0.159 Hz", "bandwidth")
    assert v == pytest.approx({"current": 2 * math.pi * 130, "dc": 17.4432, "speed": 2 * math.pi * 0.159})


def test_cli_check_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.toml"
    assert main(["tune", "--bandwidth", "current=130Hz,dc=2.78Hz,speed=0.159Hz",
                 "--damping", "current=1,dc=1.618,speed=1.4", "--write", str(good), "--no-plots"]) == 0
    written = load_config(good)
    assert written.controller.K_Pi == pytest.approx(Config().controller.K_Pi, rel=1e-4)
    assert written.tuning.dc_bw == pytest.approx(2 * math.pi * 2.78)
    assert main(["tune", "--check", str(good)]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nK_Pi = -8.0\n")
    capsys.readouterr()
    assert main(["tune", "--check", str(bad)]) == 1
    assert "current loop is unstable" in capsys.readouterr().err
    # never overwrite silently
    assert main(["tune", "--damping", "dc=1.5", "--write", str(good), "--no-plots"]) == 2
    assert main(["tune", "--bandwidth", "curent=1Hz", "--no-plots"]) == 2
