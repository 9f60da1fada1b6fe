"""Registry of controllers that ``afe simulate`` and ``afe compare`` can run.

Every runner has the signature
``run(cfg, profile, eta0, *, plant_cfg=None, **options) -> dict`` and returns
the trajectory dict of :func:`ocp.closed_loop.simulate` (``eta`` (T+1, 10),
``u`` (T, 2), ``d`` (T, 3), ``signals`` (T, n)) plus, where it has them,
``step_time`` (T,) seconds of computation per control step. ``cfg`` is the
model the controller knows; ``plant_cfg`` (default ``cfg``) is the drive it
acts on, for model-mismatch studies. Runners are imported only when used.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable

import numpy as np

from ocp.closed_loop import simulate
from ocp.params import Config
from ocp.scenarios import Profile, disturbance

__all__ = ["CONTROLLERS", "get_runner", "run_base"]


def run_base(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
             **_: Any) -> dict[str, np.ndarray]:
    """The PI cascade alone (u = 0)."""
    plant = plant_cfg or cfg
    return simulate(plant, eta0, disturbance(profile, plant.drive))


CONTROLLERS: dict[str, str] = {
    "base": "afe.controllers:run_base",
    "rpb": "rpb.export:run_rpb",
    "mpc": "ocp.mpc:run_mpc",
    "mpc-oracle": "ocp.mpc:run_mpc_oracle",
}


def get_runner(name: str) -> Callable[..., dict[str, np.ndarray]]:
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")
    module, func = CONTROLLERS[name].split(":")
    return getattr(importlib.import_module(module), func)
