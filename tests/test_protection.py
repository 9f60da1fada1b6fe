"""The drive's protection envelope: a run past a trip limit is marked with the step and the signal in every
output, and the report counts the trips per controller; the numbers themselves do not change."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from ocp.model.metrics import untimed

from afe.cli import main
from compare.run.metrics import protection_trips
from ocp.model.params import Config, ConfigError, load_config

#: a deep phase-C fault on which the base cascade's |i_g| peaks at about 1.023 i_max
PROFILE = ["--profile", "phase_c:100:600:1", "--steps", "1000"]


def _simulate(tmp_path: Path, name: str, capsys, config: str | None = None) -> tuple[dict, dict, str]:
    argv = ["simulate", *PROFILE, "--json", "--out", str(tmp_path / name)]
    if config is not None:
        path = tmp_path / f"{name}.toml"
        path.write_text(config)
        argv += ["--config", str(path)]
    assert main(argv) == 0
    captured = capsys.readouterr()
    with np.load(tmp_path / name / "phase_c_1.00_100_600_base.npz") as z:
        traj = {k: z[k] for k in z.files}
    return json.loads(captured.out), traj, captured.err


def test_a_run_past_a_trip_limit_is_marked_with_step_and_signal(tmp_path, capsys):
    plain, _, err = _simulate(tmp_path, "plain", capsys)
    assert plain["tripped"] == 0 and plain["trip_step"] is None and "TRIPPED" not in err
    low, traj, err = _simulate(tmp_path, "low", capsys, "[protection]\ni_trip = 1.02\n")
    i_max = Config().drive.i_max
    i_norm = np.hypot(traj["eta"][1:, 2], traj["eta"][1:, 3])
    first = int(np.argmax(i_norm > 1.02 * i_max)) + 1  # steps 1..T
    assert i_norm.max() > 1.02 * i_max
    assert low["tripped"] == 1 and low["trip_step_i_g"] == low["trip_step"] == first
    assert low["trip_step_v_dc"] is None
    assert f"TRIPPED the drive's protection at step {first}: |i_g| above 1.02 i_max" in err
    # the limits mark the run; they change none of its numbers
    assert {k: v for k, v in untimed(low).items() if not k.startswith("trip")} == \
        {k: v for k, v in untimed(plain).items() if not k.startswith("trip")}


def test_trip_steps_of_each_signal():
    cfg = Config()
    eta = np.zeros((6, 10))
    eta[:, 1] = cfg.drive.v_ref
    eta[4, 1] = 1.21 * cfg.drive.v_ref  # state at step 4
    eta[2, 2] = 1.6 * cfg.drive.i_max   # state at step 2
    assert protection_trips({"eta": eta}, cfg) == {"tripped": 1, "trip_step": 2, "trip_step_i_g": 2,
                                                   "trip_step_v_dc": 4}
    eta[0, 2] = 5 * cfg.drive.i_max  # the initial state is not the run's
    eta[2, 2] = 0.0
    assert protection_trips({"eta": eta}, cfg)["trip_step"] == 4


@pytest.mark.parametrize("text, named", [
    ("[protection]\nv_dc_trip = 1.01\n", "protection.v_dc_trip = 1.01 is invalid: must be above the top of the v_dc band"),
    ("[protection]\ni_trip = 0.9\n", "protection.i_trip = 0.9 is invalid: must be in (1, 10]"),
    ("[protection]\ni_trip = 20.0\n", "protection.i_trip = 20.0 is invalid"),
    ("[protection]\nv_dc_trip = 4.0\n", "protection.v_dc_trip = 4.0 is invalid: must be <= 3"),
    ("[protection]\ni_trip = nan\n", "protection.i_trip = nan is invalid: must be finite"),
])
def test_protection_limits_are_validated(text, named, tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert named in str(exc.value) and str(path) in str(exc.value)


def test_the_report_counts_trips_per_controller(tmp_path, capsys):
    path = tmp_path / "short.toml"
    path.write_text("[scenarios]\nfault_start = 100\nfault_length = 200\nhorizon = 400\n"
                    "[protection]\ni_trip = 1.001\n")
    out = tmp_path / "rep"
    rc = main(["compare", "--config", str(path), "--controllers", "base,pi-ff", "--scenarios", "heldout:0-2",
               "--workers", "1", "--out", str(out), "--no-progress"])
    assert rc == 0
    with open(out / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    cfg = load_config(path)
    tripped = {}
    for r in rows:
        assert (r["tripped"] == "1") == (float(r["i_g_max"]) > 1.001 * cfg.drive.i_max)
        tripped.setdefault(r["controller"], []).append(r["tripped"] == "1")
    assert any(any(v) for v in tripped.values())
    records = json.loads((out / "metrics.json").read_text())["records"]
    assert [r["metrics"]["tripped"] for r in records] == [int(r["tripped"]) for r in rows]
    report = (out / "report.md").read_text()
    assert "## Protection trips" in report
    for c, v in tripped.items():
        assert f"| {c} | 3 | {sum(v)} | {sum(v)} | 0 |" in report
