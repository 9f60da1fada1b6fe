"""``afe train --nproc 2``: the training processes die with their parent whatever ends it, and a training
process that dies is one line from the parent (exit 1), not a traceback."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: ``afe`` with training not compiled (torch.compile costs more than these tiny runs)
AFE = ("import functools, sys\nimport rpb.train as t\nt.train = functools.partial(t.train, compile=False)\n"
       "from afe.cli import main\nsys.exit(main(sys.argv[1:]))\n")
TINY = ("[scenarios]\nn_train = 4\nn_heldout = 2\nfault_start = 10\nfault_length = 40\nfault_jitter = 8\n"
        "horizon = 64\n[rpb]\nn_states = 4\nn_neurons = 4\n[train]\nbatch = 2\nn_val = 2\n")

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def _trainers(parent: int) -> list[int]:
    """The parent's spawned training processes (not multiprocessing's resource tracker)."""
    out = []
    for pid in Path(f"/proc/{parent}/task/{parent}/children").read_text().split():
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        if b"spawn_main" in cmd:
            out.append(int(pid))
    return sorted(out)


def _start(tmp_path: Path) -> tuple[subprocess.Popen, list[int]]:
    """``afe train --nproc 2`` as a background job of a script (SIGINT ignored), once both processes train."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", AFE, "train", "--config", str(cfg), "--nproc", "2", "--epochs",
                             "100000", "--out", str(out), "--no-progress"], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    t0 = time.monotonic()
    while not (out / "last.safetensors").exists():  # the first epoch is done: both processes train
        if proc.poll() is not None or time.monotonic() - t0 > 180:
            proc.kill()
            raise AssertionError(f"training did not start: {proc.communicate()[1]}")
        time.sleep(0.2)
    children = _trainers(proc.pid)
    assert len(children) == 2
    return proc, children


def _gone_within(pids: list[int], seconds: float) -> bool:
    t0 = time.monotonic()
    while any(_alive(p) for p in pids):
        if time.monotonic() - t0 > seconds:
            return False
        time.sleep(0.1)
    return True


@pytest.mark.parametrize("sig", [signal.SIGTERM, pytest.param(signal.SIGKILL, marks=pytest.mark.slow)])
def test_training_processes_die_with_their_parent(sig, tmp_path):
    proc, children = _start(tmp_path)
    try:
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        assert _gone_within(children, 10.0), "a training process outlived its parent by 10 s"
    finally:
        for p in children:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
    if sig == signal.SIGTERM:
        assert proc.returncode == 143
        assert err.strip().splitlines()[-1] == "afe train: interrupted (SIGTERM); finished results are kept"
        assert "Traceback" not in err


@pytest.mark.slow
def test_a_killed_training_process_is_one_line_and_stops_the_other(tmp_path):
    proc, children = _start(tmp_path)
    try:
        os.kill(children[1], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
        assert _gone_within(children, 10.0)
    finally:
        for p in children:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
    assert proc.returncode == 1
    assert "Traceback" not in err and "ProcessExitedException" not in err
    assert re.fullmatch(r"afe train: error: training process [01] of 2 was killed \(SIGKILL\); the others were "
                        r"stopped; the last checkpoint \(last\.safetensors\) is kept: afe train --resume continues "
                        r"from it; finished results are kept", err.strip().splitlines()[-1]), err
