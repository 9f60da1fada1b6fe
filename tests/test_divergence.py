"""A diverged or non-finite run is never a result; unphysical values are refused when read; JSON is strict."""

import json
import math

import numpy as np
import pytest
import torch

from afe.cli import main
from afe.common import print_json
from compare.report.document import _family_summary, _figures, _headline, _spectrum_table
from compare.run.scenarios import family
from compare.run.suite import Task, _guarded_task, _runner_path
from ocp.model.closed_loop import DivergedError, simulate
from ocp.runtime.jsonio import dumps
from ocp.model.metrics import trajectory_metrics
from ocp.model.params import ENVELOPE, Config, ConfigError, ControllerParams, DriveParams
from ocp.model.scenarios import disturbance, parse_profile, phase_drop
from ocp.model.steady_state import operating_point


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"non-standard JSON literal {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("value", [{"C": 1e-9}, {"L": 1e-9}, {"h": 0.002}])
def test_unstable_loop_stops_naming_step_and_state(value, eta0):
    cfg = Config(drive=DriveParams(**value))
    prof = phase_drop(400, 100, 300, 1.0)
    with pytest.raises(DivergedError, match=r"diverged at step \d+ \(t = .* s\): .* \(allowed .*\).*likely cause: "
                                            r"the closed loop is unstable"):
        simulate(cfg, eta0, disturbance(prof, cfg.drive))


def test_non_finite_input_is_named_as_the_cause(cfg, eta0):
    d = disturbance(phase_drop(300, 50, 250, 0.5), cfg.drive)
    d[120:, 0] = math.nan
    with pytest.raises(DivergedError, match=r"the disturbance .* is not finite from step 120"):
        simulate(cfg, eta0, d)
    u = np.zeros((300, 2))
    u[40] = math.inf
    with pytest.raises(DivergedError, match=r"offset u .* not finite from step 40"):
        simulate(cfg, eta0, disturbance(phase_drop(300, 50, 250, 0.5), cfg.drive), u)


def test_metrics_of_a_diverged_trajectory_are_refused(cfg, eta0):
    traj = simulate(cfg, eta0, disturbance(phase_drop(200, 50, 150, 1.0), cfg.drive))
    assert math.isfinite(trajectory_metrics(traj, cfg)["cost"])  # the check only looks
    bad = {**traj, "eta": traj["eta"].copy()}
    bad["eta"][77, 1] = -1e4  # v_dc of -10 kV
    with pytest.raises(DivergedError, match=r"step 77 .* v_dc = -1e\+04 V"):
        trajectory_metrics(bad, cfg)


@pytest.mark.parametrize("make, match", [
    (lambda: DriveParams(h=0.003), r"drive\.h = 0\.003 is invalid: must be <= 0\.002 s"),
    (lambda: DriveParams(load_fraction=100.0), r"drive\.load_fraction = 100\.0 is invalid: must be in \[0, 2\]"),
    (lambda: DriveParams(v_ref=100.0), r"drive\.v_ref = 100\.0 is invalid: the converter cannot reach"),
    (lambda: Config(drive=DriveParams(i_max=1e-3)), r"drive\.i_max = 0\.001 is invalid: the drive cannot carry"),
    (lambda: parse_profile("load:300:600:nan", Config()), r"load fraction nan is invalid: must be in \[-2, 2\]"),
    (lambda: parse_profile("load:300:600:100", Config()), r"load fraction 100\.0 is invalid"),
])
def test_unphysical_values_are_refused_when_read(make, match):
    with pytest.raises(ConfigError, match=match):
        make()
    assert ENVELOPE.load_max == 2.0


def test_no_operating_point_for_a_wild_current_gain():
    with pytest.raises(ValueError, match=r"no operating point"):
        operating_point(Config(controller=ControllerParams(K_Pi=-1000.0)))


def test_simulate_command_exits_non_zero_on_divergence(tmp_path, capsys):
    conf = tmp_path / "c.toml"
    conf.write_text("[drive]\nC = 1e-9\n")
    rc = main(["simulate", "--config", str(conf), "--profile", "phase_c:300:600:1", "--json",
               "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert rc != 0
    assert "diverged at step" in captured.err and "v_dc" in captured.err
    assert "NaN" not in captured.out
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_suite_shows_a_diverged_run_as_failed():
    bad = Config(drive=DriveParams(C=1e-9))
    sc = family(Config(), "heldout")[0]
    record, traj = _guarded_task(bad, Task("base", sc), None, _runner_path(Task("base", sc)))
    assert "error" in record and "DivergedError" in record["error"] and traj is None
    assert record["metrics"] == {}
    assert "| base | failed |" in _headline([record], sc.name, Config())
    assert "| heldout | base | 1 | 1 |" in _family_summary([record])
    assert "| base | failed |" in _spectrum_table([record], sc.name)


def test_figure_captions_name_a_failed_run(cfg, eta0, tmp_path):
    test = family(cfg, "test")[0]
    base = simulate(cfg, eta0, disturbance(test.profile, cfg.drive))
    ok = {"controller": "base", "scenario": "test", "family": "test", "metrics": trajectory_metrics(base, cfg)}
    bad = {"controller": "rpb", "scenario": "test", "family": "test", "metrics": {}, "error": "DivergedError: ..."}
    figs = _figures([ok, bad], {"test": {"base": base}}, cfg, test.profile, tmp_path)
    assert figs and all(cap.endswith("(rpb: failed, not shown)") for cap, _ in figs)


def test_json_output_is_strict(capsys):
    data = {"a": math.nan, "b": np.float64(math.inf), "c": np.array([1.0, -math.inf]), "d": (np.int64(3),)}
    print_json(data)
    assert _strict(capsys.readouterr().out) == {"a": None, "b": None, "c": [1.0, None], "d": [3]}
    assert _strict(dumps({"x": [math.nan]})) == {"x": [None]}


def test_checkpoint_with_non_finite_weights_is_refused(cfg, tmp_path, capsys):
    from rpb import checkpoint
    from rpb.imc import RpbModel

    model = RpbModel(cfg, seed=0)
    with torch.no_grad():
        next(model.parameters())[0].fill_(math.nan)
    path = checkpoint.save(tmp_path / "nan.safetensors", cfg, model)
    with pytest.raises(ValueError, match=r"non-finite values"):
        checkpoint.load_model(path, cfg)
    rc = main(["train", "--init", str(path), "--out", str(tmp_path / "run"), "--epochs", "1", "--no-progress"])
    assert rc == 2 and "non-finite values" in capsys.readouterr().err
    assert not (tmp_path / "run" / "last.safetensors").exists()
