"""Configuration: the preset, TOML round trip, and a clear error for each kind of bad input."""

import dataclasses
import math

import numpy as np
import pytest

from afe.cli import main
from ocp.model.params import (Config, ConfigError, ControllerParams, DriveParams, RenParams, ScenarioParams, TrainParams,
                        load_config, save_config)
from ocp.model.scenarios import Fault, Profile, parse_profile


def test_preset_is_default_and_round_trips(tmp_path):
    cfg = Config()
    assert cfg.drive.tau_l == pytest.approx(44356, rel=1e-4)
    assert cfg.drive.steps_per_period == 80
    path = save_config(cfg, tmp_path / "paper.toml")
    assert load_config(path) == cfg
    with pytest.raises(FileExistsError, match="exists"):
        save_config(cfg, path)


@pytest.mark.parametrize("name", ["h", "C", "L", "M"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_physical_parameter(name, value):
    with pytest.raises(ConfigError, match=rf"drive\.{name} = {value} is invalid: must be > 0"):
        DriveParams(**{name: value})


@pytest.mark.parametrize("name,value", [("K_Pi", 1.45644), ("K_Iv", 1.2), ("K_Pw", -3.4e4)])
def test_gain_of_wrong_sign(name, value):
    with pytest.raises(ConfigError, match=rf"controller\.{name} = {value} is invalid: must be [<>] 0"):
        ControllerParams(**{name: value})


@pytest.mark.parametrize("depth", [-0.1, 1.5])
def test_depth_outside_unit_interval(depth):
    with pytest.raises(ConfigError, match=r"depth Delta = .* must be in \[0, 1\]"):
        Profile(1000, (Fault(100, 200, depth),))
    with pytest.raises(ConfigError, match=r"scenarios\.test_fault1_depth = .* must be in \[0, 1\]"):
        ScenarioParams(test_fault1_depth=depth)


def test_fault_ending_before_start_or_outside_horizon():
    with pytest.raises(ConfigError, match=r"ends \(step 100\) before it starts \(step 200\)"):
        Profile(1000, (Fault(200, 100, 1.0),))
    with pytest.raises(ConfigError, match=r"outside the horizon \[0, 1000\)"):
        Profile(1000, (Fault(900, 1200, 1.0),))
    with pytest.raises(ConfigError, match=r"test_fault2_end = 9000 is invalid: the fault ends before it starts"):
        ScenarioParams(test_fault2_end=9000, test_fault2_start=9100)
    with pytest.raises(ConfigError, match=r"test_fault2_end = 12000 is invalid: outside the horizon"):
        ScenarioParams(test_fault2_end=12000)
    with pytest.raises(ConfigError, match=r"phase_c_1.00_1500_1400.* before it starts"):
        parse_profile("phase_c:1500:1400:1", Config())


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nan_and_infinity(value):
    with pytest.raises(ConfigError, match=r"drive\.R = .* must be finite \(not NaN or infinity\)"):
        DriveParams(R=value)


def test_unknown_key_suggests_closest(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[drive]\nCdc = 0.004\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: unknown key 'drive\.Cdc'; did you mean 'drive\.C'\?"):
        load_config(path)
    path.write_text("[controler]\nK_Pi = -1.0\n")
    with pytest.raises(ConfigError, match=r"unknown section 'controler'; did you mean 'controller'\?"):
        load_config(path)


def test_wrong_type_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match=r"scenarios\.n_train = 2\.5 is invalid: must be an integer"):
        ScenarioParams(n_train=2.5)
    path = tmp_path / "broken.toml"
    path.write_text("[drive\nh = 1")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_cli_reports_config_errors(tmp_path, capsys):
    path = tmp_path / "neg.toml"
    path.write_text("[drive]\nC = -4e-3\n")
    assert main(["simulate", "--config", str(path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "drive.C = -0.004 is invalid: must be > 0" in err


def test_config_file_reaches_the_equations(tmp_path):
    """A value from the file changes the simulation the CLI runs, and only through its own physics."""
    path = tmp_path / "c.toml"
    path.write_text("[drive]\nC = 8e-3\n")
    args = ["simulate", "--profile", "phase_c:100:500:1", "--steps", "600", "--json"]
    assert main([*args, "--out", str(tmp_path / "paper")]) == 0
    assert main([*args, "--config", str(path), "--out", str(tmp_path / "big_c")]) == 0
    stem = "phase_c_1.00_100_500_base.npz"
    v_paper = np.load(tmp_path / "paper" / stem)["eta"][:, 1]
    v_big_c = np.load(tmp_path / "big_c" / stem)["eta"][:, 1]
    # C does not enter the steady state (dv/dt = 0 there) but scales every change of v_dc: from
    # (nearly) the same state, the first step the fault reaches v_dc moves it half as far
    assert v_big_c[0] == pytest.approx(v_paper[0], rel=1e-12)
    assert (v_big_c[102] - v_big_c[101]) == pytest.approx(0.5 * (v_paper[102] - v_paper[101]), rel=1e-2)
    assert v_big_c.min() > v_paper.min() + 10.0  # a stiffer DC link sags less


def test_simulate_cli_writes_and_refuses_overwrite(tmp_path, capsys):
    args = ["simulate", "--profile", "phase_c:100:900:1", "--steps", "1200", "--out", str(tmp_path), "--json"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert '"v_dc_min"' in out
    assert (tmp_path / "phase_c_1.00_100_900_base.npz").exists()
    assert (tmp_path / "phase_c_1.00_100_900_base.png").exists()
    assert main(args) == 2
    assert "exists; use --force" in capsys.readouterr().err


def test_ren_init_choices_are_checked():
    with pytest.raises(ConfigError, match=r"train\.ren_init = 'fast' is invalid: must be 'random' or 'slow'"):
        TrainParams(ren_init="fast")
    with pytest.raises(ConfigError, match=r"train\.never_against = 'paper' is invalid: must be 'own' or 'own\+paper'"):
        TrainParams(never_against="paper")
    with pytest.raises(ConfigError, match=r"train\.ren_tau_min = 500.0 is invalid: must be <= train\.ren_tau_max"):
        TrainParams(ren_tau_min=500.0)
    with pytest.raises(ConfigError, match=r"train\.ren_tau_max = 5000.0 is invalid: its pole .* < 1 - rpb\.eps"):
        Config(train=TrainParams(ren_tau_max=5000.0, ren_tau_min=5000.0))
    Config(train=TrainParams(ren_tau_max=5000.0, ren_tau_min=5000.0), rpb=RenParams(eps=1e-4))  # a smaller eps admits it


def test_rpb_gamma_is_checked():
    assert RenParams().gamma == 0.0  # the contracting REN of the paper
    with pytest.raises(ConfigError, match=r"rpb\.gamma = -1\.0 is invalid: must be >= 0"):
        RenParams(gamma=-1.0)
    with pytest.raises(ConfigError, match=r"train\.ren_init = 'slow' is invalid with rpb\.gamma = 0\.5"):
        Config(rpb=RenParams(gamma=0.5), train=TrainParams(ren_init="slow"))
