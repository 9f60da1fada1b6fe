"""Output folders are checked before the work; an OSError on writing is one line naming the path."""

import errno

import pytest

import afe.cmd_bounds
import afe.cmd_compare
import afe.cmd_simulate
import rpb.train
from afe.cli import main

COMMANDS = {
    "simulate": (["simulate", "--profile", "balanced", "--steps", "10"], afe.cmd_simulate, "initial_state"),
    "bounds": (["bounds", "--profile", "balanced", "--steps", "10", "--workers", "1"], afe.cmd_bounds,
               "bound_profiles"),
    "compare": (["compare", "--controllers", "base", "--scenarios", "heldout:0", "--workers", "1"],
                afe.cmd_compare, "run_suite"),
    "train": (["train", "--epochs", "1", "--no-progress"], rpb.train, "train"),
}


def _no_work(*args, **kwargs):
    raise AssertionError("the work started before the output folder was checked")


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("where", ["file", "under_file"])
def test_bad_output_folder_is_refused_before_the_work(command, where, tmp_path, monkeypatch, capsys):
    argv, module, work = COMMANDS[command]
    monkeypatch.setattr(module, work, _no_work)
    blocker = tmp_path / "results.txt"
    blocker.write_text("not a folder")
    out = blocker if where == "file" else blocker / "sub"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{blocker} is a file" in err
    assert blocker.read_text() == "not a folder"


def test_unwritable_output_folder_is_refused(tmp_path, monkeypatch, capsys):
    argv, module, work = COMMANDS["simulate"]
    monkeypatch.setattr(module, work, _no_work)
    assert main([*argv, "--out", "/proc/afe-results"]) == 2  # read-only even for root
    assert "--out /proc/afe-results is not writable" in capsys.readouterr().err


def test_os_error_on_writing_is_one_line_naming_the_path(tmp_path, monkeypatch, capsys):
    target = tmp_path / "out" / "balanced_base.npz"

    def full_disk(path, **arrays):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(afe.cmd_simulate, "save_npz", full_disk)
    assert main(["simulate", "--profile", "balanced", "--steps", "10", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert err == f"afe simulate: error: cannot write {target}: No space left on device; finished results are kept\n"


@pytest.mark.parametrize("command", list(COMMANDS))
def test_ctrl_c_in_every_command_exits_130_keeping_results(command, tmp_path, monkeypatch, capsys):
    argv, module, work = COMMANDS[command]

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(module, work, interrupted)
    assert main([*argv, "--out", str(tmp_path / "out")]) == 130
    assert capsys.readouterr().err == f"afe {command}: interrupted; finished results are kept\n"
