"""What a compare run runs: the controllers chosen, their options, the tasks, and the notes that explain them.

Everything here reads the registry (:mod:`compare.run.controllers`); the command
line (``afe compare``) only parses its arguments into these calls.
"""

from __future__ import annotations

from typing import Any

from ocp.model.params import Config, ConfigError

from compare.run import controllers as registry
from compare.run.scenarios import FAMILIES, family, select
from compare.run.suite import Task

__all__ = ["DEFAULT_COSTLY", "choose", "parse_options", "build_tasks", "scenario_rows", "notes"]

#: the costly controllers' scenarios on the shipped defaults: a run of the Ipopt NMPCs costs 30-45 s here, and these
#: two each keep `./dev compare` within 10 minutes on a 2-core machine (docs/performance.md)
DEFAULT_COSTLY = "test_first,heldout:0"


def parse_options(specs: list[str]) -> dict[str, dict[str, Any]]:
    """``NAME.KEY=VALUE`` strings -> ``{NAME: {KEY: VALUE}}``, checked against the registry's ``options``."""
    out: dict[str, dict[str, Any]] = {}
    for spec in specs:
        head, eq, value = spec.partition("=")
        name, dot, key = head.partition(".")
        if not (eq and dot and name and key):
            raise ConfigError(f"option {spec!r} must read NAME.KEY=VALUE, e.g. rpb.checkpoint=FILE")
        allowed = registry.get(name).options
        if key not in allowed:
            raise ConfigError(f"option {spec!r}: controller {name!r} takes "
                              f"{', '.join(allowed) if allowed else 'no options'}")
        out.setdefault(name, {})[key] = value
    return out


def choose(spec: str | None, options: dict[str, dict[str, Any]]) -> tuple[list[str], list[str]]:
    """The controllers of a run (``spec``: comma-separated names; None: every available one) and notes
    on those left out. The reference controller is always needed."""
    status = registry.availability(options)
    if spec is None:
        chosen = [c for c, s in status.items() if s == "ok"]
        left_out = [f"`{c}` is not in this run: {s}" for c, s in status.items() if s != "ok"]
    else:
        chosen, left_out = [c.strip() for c in spec.split(",") if c.strip()], []
        for c in chosen:
            registry.get(c)
            if status[c] != "ok":
                raise ValueError(f"controller {c!r} is {status[c]}")
    ref = registry.reference().name
    if ref not in chosen:
        raise ValueError(f"the reference controller {ref!r} is needed (residuals, claims); add it to --controllers")
    return chosen, left_out


def build_tasks(cfg: Config, controllers: list[str], specs: str, costly: str) -> list[Task]:
    """One task per (controller, scenario): the costly controllers on ``costly``, the others on ``specs``.

    The bound runs wherever the cheap controllers do; on a model-mismatch scenario it is solved on
    the mismatched plant (:mod:`compare.run.suite`).
    """
    cheap_sc = select(cfg, specs.split(","))
    costly_sc = select(cfg, costly.split(","))
    tasks = []
    for name in controllers:
        c = registry.get(name)
        tasks += [Task(name, sc) for sc in (costly_sc if c.costly else cheap_sc)]
    return tasks


def scenario_rows(cfg: Config, tasks: list[Task]) -> list[list[Any]]:
    """Rows ``[family, "n of N", example description]`` of the report's scenario table."""
    rows = []
    for fam in FAMILIES:
        names = list(dict.fromkeys(t.scenario.name for t in tasks if t.scenario.family == fam))
        if names:
            rows.append([fam, f"{len(names)} of {len(family(cfg, fam))}",
                         next(t.scenario for t in tasks if t.scenario.name == names[0]).describe()])
    return rows


def notes(controllers: list[str], specs: str, costly_specs: str) -> list[str]:
    """What a reader of the report needs to know about this run's choices."""
    all_costly = [c.name for c in registry.REGISTRY.values() if c.costly]
    costly = [c for c in controllers if c in all_costly]
    return [f"Controllers: {', '.join(controllers)}. "
            f"{', '.join(costly) if costly else 'The costly controllers (' + ', '.join(all_costly) + ')'} run on "
            f"`{costly_specs}` only: a run of theirs costs minutes (docs/performance.md has the suite's "
            f"wall time). The others run on `{specs}`.",
            "Mismatch scenarios: the plant's C or L is off by the factor shown; every controller keeps the "
            "nominal model; the initial state is the mismatched plant's own operating point; the OCP bound "
            "is solved on the mismatched plant (the best any controller could do knowing the true plant).",
            "Residuals compare each run with the base controller's run on the same scenario; "
            "`residual_v_dc` is the largest difference over the last grid period of the horizon. The base "
            "controller needs about a second to bring v_dc back after a deep fault, so on the 2000-step "
            "scenarios the residual mostly measures how much faster a controller recovers; the test profile, "
            "with 1.45 s between its faults, is where convergence to the same trajectory is checked (claims)."]
