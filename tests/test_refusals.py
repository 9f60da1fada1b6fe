"""Bad input is refused before any work, with exit 2 and one line naming the option, the file or the field;
exit codes 1 / 143; ``--json`` prints the document alone on stdout."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import afe.cmd_bounds
import afe.cmd_compare
import afe.cmd_simulate
import rpb.train
from afe.cli import main
from afe.common import MAX_STEPS, max_workers
from ocp.runtime.executor import run_tasks
from ocp.control.cascades import gains_file

ROOT = Path(__file__).resolve().parent.parent


def _no_work(*args, **kwargs):
    raise AssertionError("the work started before the input was checked")


@pytest.fixture()
def no_work(monkeypatch):
    for module, name in ((afe.cmd_compare, "run_suite"), (afe.cmd_bounds, "bound_profiles"),
                         (afe.cmd_simulate, "initial_state"), (rpb.train, "train")):
        monkeypatch.setattr(module, name, _no_work)


@pytest.mark.parametrize("argv, message", [
    (["compare", "--workers", "0"], "argument --workers: 0 is invalid: must be an integer in 1.."),
    (["compare", "--workers", "-1"], "argument --workers: -1 is invalid"),
    (["compare", "--workers", "1000"], f"argument --workers: 1000 is invalid: must be an integer in 1..{max_workers()}"),
    (["bounds", "--workers", "1000"], "argument --workers: 1000 is invalid"),
    (["compare", "--worker-timeout", "nan"], "argument --worker-timeout: nan is invalid: must be a finite number"),
    (["bounds", "--worker-timeout", "inf"], "argument --worker-timeout: inf is invalid"),
    (["bounds", "--worker-timeout", "0"], "argument --worker-timeout: 0 is invalid"),
    (["simulate", "--steps", "2000000000"], f"argument --steps: 2000000000 is invalid: must be an integer in 1..{MAX_STEPS}"),
    (["bounds", "--profile", "balanced", "--steps", "2000000000"], "argument --steps: 2000000000 is invalid"),
    (["tune", "--optimize", "--iterations", "100000000"], "argument --iterations: 100000000 is invalid"),
    (["train", "--epochs", "100000000"], "argument --epochs: 100000000 is invalid"),
    (["train", "--nproc", "1000"], "argument --nproc: 1000 is invalid"),
])
def test_sizes_and_timeouts_out_of_range_are_refused_before_the_work(argv, message, tmp_path, capsys, no_work):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(out)])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_library_call_refuses_a_timeout_that_never_ends():
    with pytest.raises(ValueError, match="worker_timeout = nan is invalid"):
        next(run_tasks(print, [(1,)], scheduler="tcp://127.0.0.1:1", worker_timeout=float("nan")))


@pytest.mark.parametrize("argv, named", [
    (["compare", "--controllers", "base,rpb", "--checkpoint", "/nonexistent.safetensors"],
     "--checkpoint /nonexistent.safetensors: no such file"),
    (["compare", "--option", "pi-tuned.gains=/nonexistent.toml"], "--option pi-tuned.gains /nonexistent.toml: no such file"),
    (["compare", "--option", "rpb-robust.checkpoint=/nonexistent.safetensors"],
     "--option rpb-robust.checkpoint /nonexistent.safetensors: no such file"),
    (["simulate", "--controller", "rpb", "--checkpoint", "/nonexistent.safetensors"],
     "--checkpoint /nonexistent.safetensors: no such file"),
    (["train", "--init", "/nonexistent.safetensors"], "--init /nonexistent.safetensors: no such file"),
])
def test_options_naming_missing_files_are_refused_before_any_run(argv, named, tmp_path, capsys, no_work):
    out = tmp_path / "new" / "out"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and named in err
    assert not (tmp_path / "new").exists()  # a refused command leaves no empty --out behind


GAINS = "[controller]\nK_Pv = -0.3\nK_Iv = -1.6\n"


@pytest.mark.parametrize("text, named", [
    ("[tuning]\ndc_bw = 20.0\n", "has no [controller] section"),
    ("# gains for a site\n", "has no [controller] section"),
    (GAINS + "[drive]\nC = 8e-3\n", "has the section [drive], which a gain file does not set"),
    (GAINS + "[drive]\nC = 8e-3\n[loss]\nalpha_v = 1.0\n", "has the sections [drive], [loss]"),
])
def test_a_gain_file_must_hold_the_sections_it_claims(text, named, tmp_path, capsys, no_work):
    path = tmp_path / "gains.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=named.replace("[", r"\[").replace("]", r"\]")):
        gains_file(path)
    assert main(["compare", "--controllers", "base,pi-tuned", "--option", f"pi-tuned.gains={path}",
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"gain file {path}" in err and named in err and err.count("\n") == 1


def test_a_gain_file_with_its_sections_gives_its_gains(tmp_path):
    path = tmp_path / "gains.toml"
    path.write_text(GAINS + "[tuning]\ndc_bw = 20.0\n")
    gains = gains_file(path)
    assert (gains.K_Pv, gains.K_Iv) == (-0.3, -1.6)


def test_a_reversed_index_range_is_named_as_reversed(tmp_path, capsys, no_work):
    assert main(["compare", "--controllers", "base", "--scenarios", "heldout:5-2", "--out", str(tmp_path / "o")]) == 2
    assert "scenario indices '5-2' are reversed: write 2-5" in capsys.readouterr().err


def test_a_binary_config_is_named(tmp_path, capsys, no_work):
    path = tmp_path / "config.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    assert main(["simulate", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"config file '{path}' is not valid TOML" in err and err.count("\n") == 1


def test_a_refused_command_removes_the_out_folder_it_created(tmp_path, capsys):
    out = tmp_path / "a" / "b"
    assert main(["train", "--resume", "--out", str(out)]) == 2
    assert "cannot resume" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    out.mkdir(parents=True)  # one that existed before is kept
    assert main(["train", "--resume", "--out", str(out)]) == 2
    assert out.is_dir()


def test_sigterm_is_handled_as_ctrl_c_and_exits_143(tmp_path, monkeypatch, capsys):
    def terminated(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        raise AssertionError("SIGTERM did not stop the work")

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(afe.cmd_simulate, "initial_state", terminated)
    assert main(["simulate", "--profile", "balanced", "--steps", "10", "--out", str(tmp_path / "o")]) == 143
    assert capsys.readouterr().err == "afe simulate: interrupted (SIGTERM); finished results are kept\n"
    assert signal.getsignal(signal.SIGTERM) is before


def test_bounds_exits_1_when_solves_failed(tmp_path, monkeypatch, capsys):
    def failed(cfg, profiles, **kwargs):
        return [{"name": p.name, "status": "Maximum_Iterations_Exceeded", "success": False, "retries": []}
                for p in profiles]

    monkeypatch.setattr(afe.cmd_bounds, "bound_profiles", failed)
    rc = main(["bounds", "--profile", "balanced", "--steps", "10", "--workers", "1", "--json",
               "--out", str(tmp_path / "o")])
    captured = capsys.readouterr()
    assert rc == 1
    assert json.loads(captured.out)["summary"]["failed"] == 1  # the document alone on stdout
    assert "1 of 1 solves failed (balanced)" in captured.err


_NOISY = """
import os, sys
import afe.cmd_simulate as cmd
real = cmd.trajectory_metrics
def noisy(traj, cfg):
    os.write(1, b"a C library writes to fd 1\\n")
    print("a note printed to stdout")
    return real(traj, cfg)
cmd.trajectory_metrics = noisy
from afe.cli import main
sys.exit(main(["simulate", "--profile", "balanced", "--steps", "10", "--json", "--out", sys.argv[1]]))
"""


def test_json_stdout_is_the_document_alone_whatever_prints(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-c", _NOISY, str(tmp_path / "o")], capture_output=True, text=True,
                         cwd=ROOT, env=env, timeout=120)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["v_dc_min"] > 4999.0
    assert "a C library writes to fd 1" in res.stderr and "a note printed to stdout" in res.stderr


def test_tune_check_names_the_file_the_gain_and_the_loop_of_a_huge_gain(tmp_path, capsys):
    path = tmp_path / "gains.toml"
    path.write_text("[controller]\nK_Pv = -1e300\n")
    assert main(["tune", "--check", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and "K_Pv = -1e+300 in the dc loop" in err
    path.write_text("[controller]\nK_Pv = -inf\n")
    assert main(["tune", "--check", str(path)]) == 2
    assert "controller.K_Pv = -inf is invalid: must be finite" in capsys.readouterr().err


def test_an_interrupted_optimization_keeps_its_finished_iterations(tmp_path, monkeypatch, capsys):
    import afe.cmd_tune

    rows = [{"iteration": i, "objective": 1.0 / (i + 1), "train_cost": 1.0, "nominal_v": 0.0, "nominal_w": 0.0,
             "lr": 0.1, "refused": False, "multipliers": {"K_Pv": 1.0 + i}} for i in range(2)]

    def interrupted(cfg, settings, progress):
        for row in rows:
            progress(row)
        raise KeyboardInterrupt

    monkeypatch.setattr(afe.cmd_tune, "optimize_gains", interrupted)
    out = tmp_path / "t"
    assert main(["tune", "--optimize", "--iterations", "5", "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == (f"afe tune: interrupted; the 2 finished of 5 iterations (objective and gain multipliers each) "
                   f"are kept in {out / 'interrupted.json'}; no gains.toml was written (it is written when the "
                   "optimization ends)")
    assert json.loads((out / "interrupted.json").read_text())["history"] == rows
    assert not (out / "gains.toml").exists()


def test_a_retry_completes_the_incomplete_top_level_report(tmp_path, monkeypatch, capsys):
    import ocp.control.cascades

    cfg = tmp_path / "short.toml"
    cfg.write_text("[scenarios]\nfault_start = 100\nfault_length = 200\nhorizon = 400\n")
    out = tmp_path / "rep"
    argv = ["compare", "--config", str(cfg), "--controllers", "base,pi-ff", "--scenarios", "heldout:0",
            "--workers", "1", "--out", str(out), "--no-progress"]

    def broken(*args, **kwargs):
        raise RuntimeError("a transient failure")

    real = ocp.control.cascades.make_pi_ff
    monkeypatch.setattr(ocp.control.cascades, "make_pi_ff", broken)
    assert main(argv) == 1
    assert "**1 runs failed**" in (out / "report.md").read_text()
    monkeypatch.setattr(ocp.control.cascades, "make_pi_ff", real)
    assert main(argv) == 0  # the retry the message asks for
    report = (out / "report.md").read_text()
    assert "runs failed" not in report and "1 runs computed, 1 resumed" in report
    assert not list((out / "runs").glob("*/report.md"))
    # a complete report is kept: the next run writes into its run folder
    assert main(argv) == 0
    assert (out / "report.md").read_text() == report and list((out / "runs").glob("*/report.md"))


@pytest.mark.parametrize("gain", ["K_Pw = -1.0", "K_Pv = 0.2", "K_ff = -0.5"])
def test_a_gain_of_the_wrong_sign_is_one_line_before_any_casadi_call(gain, tmp_path, capfd):
    path = tmp_path / "neg.toml"
    path.write_text(f"[controller]\n{gain}\n")
    assert main(["simulate", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    captured = capfd.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1 and f"{path}: controller.{gain.split()[0]} = " in captured.err
