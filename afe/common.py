"""Options and helpers shared by every subcommand."""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator, TextIO

from ocp.runtime import stored
from ocp.runtime.jsonio import dumps
from ocp.model.params import Config, load_config

__all__ = ["MAX_STEPS", "MAX_ITERATIONS", "MAX_EPOCHS", "WORKERS_PER_CPU", "LOCK_NAME", "FolderBusy", "add_common",
           "config_from", "bounded_int", "max_workers", "seconds", "document_stdout", "lock_folder", "out_dir",
           "output_dir", "print_json", "refuse_overwrite", "save_npz"]

#: the longest profile a command accepts: 250 s of drive time at the preset's 0.25 ms step, ~0.3 GB of trajectory
MAX_STEPS = 1_000_000
#: the most Adam steps of ``afe tune --optimize`` (the shipped gains took 40)
MAX_ITERATIONS = 100_000
#: the most epochs of ``afe train`` (the paper trained 2600)
MAX_EPOCHS = 100_000
#: worker processes per CPU beyond which a run only slows down (each worker is one busy thread)
WORKERS_PER_CPU = 4
#: the lock file in an output folder while a command writes there (removed when it ends)
LOCK_NAME = ".afe.lock"


class FolderBusy(ValueError):
    """Another process holds the output folder's lock."""


def add_common(parser: argparse.ArgumentParser, out_default: str | None = None) -> None:
    """``--config FILE``, ``--json``, and ``--out DIR`` / ``--force`` where the command writes files."""
    parser.add_argument("--config", metavar="FILE", help="TOML configuration over the paper preset")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    if out_default is not None:
        parser.add_argument("--out", metavar="DIR", default=out_default, help=f"output folder ({out_default})")
        parser.add_argument("--force", action="store_true", help="overwrite existing output files")


def config_from(args: argparse.Namespace) -> Config:
    return load_config(args.config)


def bounded_int(low: int, high: int | Callable[[], int], unit: str = "") -> Callable[[str], int]:
    """An argparse ``type``: an integer in ``[low, high]`` (``high`` may be a function: a bound that depends
    on the machine); anything else is refused by argparse (exit 2) with the allowed range."""
    def parse(text: str) -> int:
        top = high() if callable(high) else high
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not low <= value <= top:
            raise argparse.ArgumentTypeError(f"{value} is invalid: must be an integer in {low}..{top}{unit}")
        return value

    return parse


def max_workers() -> int:
    """The most worker processes a command accepts: :data:`WORKERS_PER_CPU` per CPU."""
    return WORKERS_PER_CPU * (os.cpu_count() or 1)


def seconds(text: str) -> float:
    """An argparse ``type``: a finite number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} is invalid: must be a finite number of seconds > 0")
    return value


@contextlib.contextmanager
def document_stdout(enabled: bool = True) -> Iterator[TextIO]:
    """While the block runs, everything written to stdout goes to stderr: Python's prints and, where stdout
    is a file descriptor, what C libraries and child processes write to it. Yields the stream of the
    real stdout, for the ``--json`` document alone."""
    if not enabled:
        yield sys.stdout
        return
    real = sys.stdout
    real.flush()
    try:
        fd, err_fd = real.fileno(), sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # a stream without a descriptor (e.g. captured by pytest)
        fd = err_fd = None
    saved = os.dup(fd) if fd is not None else None
    document = os.fdopen(saved, "w") if saved is not None else real
    if fd is not None:
        os.dup2(err_fd, fd)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield document
    finally:
        sys.stderr.flush()
        if saved is not None:
            document.flush()
            os.dup2(saved, fd)
            document.close()


def print_json(data: Any, args: argparse.Namespace | None = None) -> None:
    """Strict JSON (NaN and infinities as null) on the command's document stream (``args.document``, set by
    :func:`afe.cli.main` under ``--json``), else on stdout."""
    print(dumps(data, indent=2), file=getattr(args, "document", None) or sys.stdout, flush=True)


def output_dir(path: str | Path, what: str = "--out") -> Path:
    """``path`` as a folder results can be written to, created if missing; checked before the work.

    Raises ValueError saying what is wrong: ``path`` (or a folder above it) is a file, it cannot be
    created, or it is not writable (a probe file is created and removed).
    """
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists() and not p.is_dir():
            raise ValueError(f"{what} {path} cannot be a folder: {p} is a file")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ValueError(f"{what} {path} is not writable: {exc.strerror or exc}") from None
    return path


class _Lock:
    """A held :func:`lock_folder` lock; :meth:`release` removes the lock file and unlocks."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self.fd = path, fd

    def release(self) -> None:
        if self.fd < 0:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()  # while still locked, so that nobody locks a file about to disappear
        os.close(self.fd)
        self.fd = -1


def lock_folder(folder: Path, what: str = "--out") -> _Lock:
    """Lock ``folder`` for this process (``flock`` on ``folder/.afe.lock``, which records the pid).

    The kernel drops the lock when the process ends, however it ends. Raises :class:`FolderBusy`
    naming the holder's pid when another process holds it.
    """
    path = Path(folder) / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "not yet recorded"
            os.close(fd)
            raise FolderBusy(f"{what} {folder} is in use by another afe process (pid {holder}); wait for it to "
                             f"finish or choose another {what}") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # its holder removed it as it finished: lock the new one
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return _Lock(path, fd)


def out_dir(args: argparse.Namespace, what: str = "--out") -> Path:
    """``args.out`` checked and created as :func:`output_dir`, and locked for this command
    (:func:`lock_folder`; released when :func:`afe.cli.main` returns, or when the process ends)."""
    out = output_dir(args.out, what)
    locks = getattr(args, "locks", None)
    if locks is None:
        locks = args.locks = []
    locks.append(lock_folder(out, what))
    return out


def refuse_overwrite(paths: list[Path], force: bool) -> None:
    """Raise FileExistsError naming the first existing path unless ``force``."""
    if force:
        return
    for p in paths:
        if Path(p).exists():
            raise FileExistsError(f"{p} exists; use --force to overwrite or --out to write elsewhere")


def save_npz(path: Path, **arrays: Any) -> Path:
    """Atomic ``np.savez_compressed`` (:func:`ocp.runtime.stored.save_npz`); ``path``."""
    stored.save_npz(path, arrays)
    return Path(path)
