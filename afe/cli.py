"""``afe``: the command-line tool. Each subcommand lives in the module that owns it."""

from __future__ import annotations

import argparse
import importlib
import sys

from ocp.executor import ExecutorError
from ocp.params import ConfigError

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
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, ExecutorError, FileExistsError, FileNotFoundError, ValueError) as exc:
        print(f"afe {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # writing a result failed (disk full, permissions, ...): what is written is kept
        where = f" {exc.filename}" if exc.filename else ""
        print(f"afe {args.command}: error: cannot write{where}: {exc.strerror or exc}; finished results are kept",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"afe {args.command}: interrupted; finished results are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
