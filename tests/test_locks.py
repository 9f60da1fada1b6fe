"""Every output folder is locked while a command writes there: a second command into it is refused naming the
holder's pid, and the lock dies with the process that held it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from afe.cli import main
from afe.common import LOCK_NAME, FolderBusy, lock_folder

ROOT = Path(__file__).resolve().parent.parent
#: ``afe`` with training not compiled (torch.compile costs more than these tiny runs)
AFE = ("import functools, sys\nimport rpb.train as t\nt.train = functools.partial(t.train, compile=False)\n"
       "from afe.cli import main\nsys.exit(main(sys.argv[1:]))\n")
TINY = ("[scenarios]\nn_train = 4\nn_heldout = 2\nfault_start = 10\nfault_length = 40\nfault_jitter = 8\n"
        "horizon = 64\n[rpb]\nn_states = 4\nn_neurons = 4\n[train]\nbatch = 2\nn_val = 2\n")


def _wait_for(predicate, timeout: float = 90.0) -> None:
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.1)


def test_a_held_folder_refuses_every_command_and_is_free_after(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    lock = lock_folder(out)
    assert (out / LOCK_NAME).read_text() == f"{os.getpid()}\n"
    for argv in (["train", "--epochs", "1"], ["compare", "--controllers", "base", "--scenarios", "heldout:0"],
                 ["simulate", "--profile", "balanced", "--steps", "10"]):
        assert main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--out {out} is in use by another afe process (pid {os.getpid()})" in err
    with pytest.raises(FolderBusy):
        lock_folder(out)
    lock.release()
    assert not (out / LOCK_NAME).exists()
    assert main(["simulate", "--profile", "balanced", "--steps", "10", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["balanced_base.npz", "balanced_base.png"]  # lock removed


def test_a_second_training_into_one_folder_is_refused_and_the_lock_dies_with_the_first(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-c", AFE, "train", "--config", str(cfg), "--epochs", "100000",
                              "--out", str(out), "--no-progress"], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: (out / "last.safetensors").exists())
        assert main(["train", "--config", str(cfg), "--epochs", "1", "--force", "--out", str(out),
                     "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"--out {out} is in use by another afe process (pid {first.pid})" in err
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(30)
    lock_folder(out).release()  # the kernel dropped the killed process's lock
