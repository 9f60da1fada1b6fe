"""Stronger classical baselines: the PI cascade with fault-tuned gains, with load-power feedforward, and both.

Each runner is the base closed loop (:func:`ocp.closed_loop.simulate`, ``u = 0``)
with the controller section replaced, on the plant as well as in the model
(a PI cascade has no model beyond its gains):

- ``pi-tuned``: the gains of :data:`TUNED` (``afe tune --optimize``);
- ``pi-ff``: the paper's gains with the load-power feedforward on (``K_ff = 1``, :mod:`ocp.pi_cascade`);
- ``pi-tuned-ff``: the gains of :data:`TUNED_FF` (``afe tune --optimize --feedforward``: gains and
  ``K_ff`` tuned together).

A run starts from the operating point of its own gains: the drive's states are
those of ``eta0`` (same v_dc, speed and current), the controller's integrators
hold what these gains need there, at the profile's load (``profile.load``). ``step_time`` is the time of one call of the
cascade alone (:func:`cascade_function`, CasADi SX virtual machine, call overhead
included) at each step of the trajectory, as rPB's runner times its controller.
"""

from __future__ import annotations

import time
import tomllib
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .backends import CASADI
from .closed_loop import simulate
from .params import Config, ConfigError, ControllerParams, load_config
from .pi_cascade import pi_cascade
from .scenarios import Profile, disturbance
from .steady_state import initial_state

__all__ = ["TUNED", "TUNED_FF", "GAIN_SECTIONS", "gains_file", "cascade_function", "step_times", "run_with", "run_pi_tuned",
           "run_pi_ff", "run_pi_tuned_ff"]

_CHECKPOINTS = Path(__file__).resolve().parent.parent / "rpb" / "checkpoints"
#: the shipped fault-tuned gains (``afe tune --optimize``), next to the rPB checkpoint
TUNED = _CHECKPOINTS / "pi-tuned.toml"
#: the shipped gains tuned with the feedforward (``afe tune --optimize --feedforward``)
TUNED_FF = _CHECKPOINTS / "pi-tuned-ff.toml"


#: the sections a gain file may hold: its gains, and the design targets ``afe tune --write`` puts beside them
GAIN_SECTIONS = ("controller", "tuning")


def gains_file(path: str | Path) -> ControllerParams:
    """The controller section of a TOML gain file (the other keys of the section at the preset's values).

    Raises ConfigError naming the file when it has no ``[controller]`` section (it would run the
    paper's gains under another name) or holds a section other than :data:`GAIN_SECTIONS`, e.g.
    ``[drive]``: a gain file sets the cascade's gains only; the drive is the run's (``--config``).
    """
    gains = load_config(path).controller  # refuses a missing, unreadable or invalid file, naming it
    sections = tomllib.loads(Path(path).read_text())
    if "controller" not in sections:
        raise ConfigError(f"gain file {path} has no [controller] section: it would run the paper's gains (a gain "
                          f"file holds them under [controller], as afe tune --optimize writes it)")
    other = [s for s in sections if s not in GAIN_SECTIONS]
    if other:
        raise ConfigError(f"gain file {path} has the section{'s' if len(other) > 1 else ''} "
                          f"{', '.join(f'[{s}]' for s in other)}, which a gain file does not set (only "
                          f"{', '.join(f'[{s}]' for s in GAIN_SECTIONS)}); the drive and the rest are the run's "
                          f"configuration (--config)")
    return gains


@lru_cache(maxsize=16)
def cascade_function(cfg: Config) -> ca.Function:
    """CasADi SX ``cascade(eta[10], d[3]) -> (tau_m, m_a, m_b, controller states at t+1 [6])``."""
    eta, d = ca.SX.sym("eta", 10), ca.SX.sym("d", 3)
    out = pi_cascade([eta[i] for i in range(10)], [0.0, 0.0], [d[0], d[1], d[2]], cfg.drive, cfg.controller,
                     CASADI)
    return ca.Function("cascade", [eta, d], [ca.vertcat(out.tau_m, out.m_a, out.m_b, out.xi_w, out.i_dc, out.xi_d,
                                                        out.xi_q, out.e_f, out.i_f)])


def step_times(cfg: Config, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(T,) seconds per call of :func:`cascade_function` on the states ``eta`` (T+1, 10) and ``d`` (T, 3)."""
    f = cascade_function(cfg)
    out = np.empty(d.shape[0])
    for t in range(out.size):
        t0 = time.perf_counter()
        f(eta[t], d[t])
        out[t] = time.perf_counter() - t0
    return out


def run_with(controller: ControllerParams, cfg: Config, profile: Profile, *, plant_cfg: Config | None = None,
             eta0_scale: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The closed loop of ``controller`` on the plant ``plant_cfg`` (default ``cfg``), from its operating point
    at the profile's load (times ``eta0_scale`` (10,) per state, where given: a perturbation check).

    Returns the dict of :func:`ocp.closed_loop.simulate` plus ``step_time`` (T,), s.
    """
    plant = (plant_cfg or cfg).replace(controller=controller)
    d = disturbance(profile, plant.drive)
    eta0 = initial_state(plant, profile)
    traj = simulate(plant, eta0 if eta0_scale is None else eta0 * eta0_scale, d)
    traj["step_time"] = step_times(plant, traj["eta"], d)
    return traj


def run_pi_tuned(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
                 gains: str | Path | None = None, eta0_scale: np.ndarray | None = None, **_: Any) -> dict[str, np.ndarray]:
    """``pi-tuned``: the gains of ``gains`` (default :data:`TUNED`); ``eta0`` gives way to their operating point
    (``eta0_scale``: :func:`run_with`)."""
    return run_with(gains_file(gains or TUNED), cfg, profile, plant_cfg=plant_cfg, eta0_scale=eta0_scale)


def run_pi_ff(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
              eta0_scale: np.ndarray | None = None, **_: Any) -> dict[str, np.ndarray]:
    """``pi-ff``: ``cfg``'s gains with the load-power feedforward in full (``K_ff = 1``), from its operating point
    (``eta0`` gives way to it; ``eta0_scale``: :func:`run_with`)."""
    return run_with(replace(cfg.controller, K_ff=1.0), cfg, profile, plant_cfg=plant_cfg, eta0_scale=eta0_scale)


def run_pi_tuned_ff(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
                    gains: str | Path | None = None, eta0_scale: np.ndarray | None = None, **_: Any) -> dict[str, np.ndarray]:
    """``pi-tuned-ff``: the gains and feedforward of ``gains`` (default :data:`TUNED_FF`), from their operating
    point (``eta0`` gives way to it; ``eta0_scale``: :func:`run_with`)."""
    return run_with(gains_file(gains or TUNED_FF), cfg, profile, plant_cfg=plant_cfg, eta0_scale=eta0_scale)
