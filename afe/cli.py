"""``afe``: the command-line tool. Each subcommand lives in the module that owns it."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from afe.common import document_stdout
from ocp.runtime.executor import ExecutorError, Terminated, WorkFailed, sigterm_as_interrupt
from ocp.model.params import ConfigError

#: modules that define ``register(subparsers)``, in the order of ``afe --help``
COMMAND_MODULES = (
    "afe.cmd_simulate",
    "afe.cmd_tune",
    "afe.cmd_train",
    "afe.cmd_bounds",
    "afe.cmd_compare",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="afe", description="AFE drive fault ride-through: PI, rPB, OCP, MPC.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue  # a subcommand not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one ``afe`` command; its exit status.

    0: done; 1: the work failed (a run, a write, a lost worker), finished results kept; 2: the input
    was refused (before any work; an output folder the command created is removed again); 130:
    Ctrl-C; 143: SIGTERM, handled as Ctrl-C. Under ``--json`` the document alone goes to stdout,
    every note to stderr.
    """
    args = build_parser().parse_args(argv)
    created = _absent_folders(getattr(args, "out", None))
    rc = 1
    try:
        with document_stdout(getattr(args, "json", False)) as document, sigterm_as_interrupt():
            args.document = document
            rc = _run(args)
    finally:
        for lock in getattr(args, "locks", []):
            lock.release()
        if rc == 2:
            _remove_empty(created)
    return rc


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args) or 0)
    except (ConfigError, ExecutorError, FileExistsError, FileNotFoundError, ValueError) as exc:
        print(f"afe {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except WorkFailed as exc:
        print(f"afe {args.command}: error: {exc}; finished results are kept", file=sys.stderr)
        return 1
    except OSError as exc:  # writing a result failed (disk full, permissions, ...): what is written is kept
        where = f" {exc.filename}" if exc.filename else ""
        print(f"afe {args.command}: error: cannot write{where}: {exc.strerror or exc}; finished results are kept",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (Terminated); its text, if any, says what was kept
        how = " (SIGTERM)" if isinstance(exc, Terminated) else ""
        kept = exc.args[0] if exc.args else "finished results are kept"
        print(f"afe {args.command}: interrupted{how}; {kept}", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130


def _absent_folders(out: str | None) -> list[Path]:
    """``out`` and the folders above it that do not exist yet, deepest first."""
    if out is None:
        return []
    return [p for p in (Path(out), *Path(out).parents) if not p.exists()]


def _remove_empty(folders: list[Path]) -> None:
    """Remove the folders of ``folders`` that are (still) empty, deepest first: a refused command leaves none."""
    for p in folders:
        try:
            p.rmdir()
        except OSError:  # not empty, or never created
            return


if __name__ == "__main__":
    sys.exit(main())
