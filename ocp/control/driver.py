"""The one closed-loop driver: the plant, the disturbance, the signals, the envelope and the one timer.

Every closed-loop controller (:class:`ocp.control.protocol.Controller`) runs
through :func:`run`: at each step the driver hands the controller the
measured state and disturbance, times its step (and the feedback phase of a
:class:`~ocp.control.protocol.SplitController`) with one clock, applies ``u``
to the plant (:func:`ocp.model.closed_loop.closed_loop_function`, in
generated C where a compiler exists: bit for bit the CasADi result), and
afterwards computes the signals and checks the physical envelope. A
controller whose step is generated C may also hand over its whole step
(:class:`~ocp.control.protocol.Program`), which the driver times in a C
program without Python (:func:`ocp.runtime.codegen.time_in_c`).
"""

from __future__ import annotations

import time
from functools import lru_cache
from typing import Callable

import numpy as np

from ocp.model.closed_loop import check_envelope, closed_loop_function, signals_function
from ocp.model.params import Config
from ocp.model.scenarios import Profile, disturbance
from ocp.model.steady_state import initial_state
from ocp.runtime import codegen

from .protocol import Controller, SplitController, Trajectory

__all__ = ["PROGRAM_RUNS", "plant_of", "run"]

#: runs of a controller's C program: each step's time is the least of them (a single run is slowed by
#: whatever else shares the core, e.g. the suite's other worker)
PROGRAM_RUNS = 3


@lru_cache(maxsize=16)
def _plant_step(plant: Config) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """``eta_next = f(eta, u, d)`` of the closed loop, in generated C where it compiles, else CasADi's."""
    f = closed_loop_function(plant)
    so = codegen.compile_function(f)
    if so is None:
        return lambda eta, u, d: np.asarray(f(eta, u, d)).ravel()
    cf = codegen.CFunction(f, so)

    def step(eta: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        cf.inputs[0][:], cf.inputs[1][:], cf.inputs[2][:] = eta, u, d
        cf()
        return cf.outputs[0].copy()

    return step


def plant_of(controller: Controller, cfg: Config, profile: Profile, eta0: np.ndarray,
             plant_cfg: Config | None = None, eta0_scale: np.ndarray | None = None) -> tuple[Config, np.ndarray]:
    """The drive a controller acts on and the state it starts from.

    ``plant_cfg`` (default ``cfg``) with the controller's own cascade gains where it has them
    (:attr:`~ocp.control.protocol.Controller.cascade`), which then start from their operating point at the
    profile's load instead of ``eta0``; that point is scaled per state by ``eta0_scale`` (10,) where given
    (a perturbation check perturbs ``eta0`` by the same factors).
    """
    plant = plant_cfg or cfg
    if controller.cascade is None or controller.cascade == cfg.controller:
        return plant, np.asarray(eta0, dtype=float).reshape(10)
    plant = plant.replace(controller=controller.cascade)
    start = initial_state(plant, profile)
    return plant, start if eta0_scale is None else start * eta0_scale


def run(controller: Controller, cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
        eta0_scale: np.ndarray | None = None, time_program: bool = False) -> Trajectory:
    """Run ``controller`` in closed loop on ``profile``.

    Parameters
    ----------
    controller : made from ``cfg``, the model it knows
    cfg : the model configuration
    profile : the faults and load steps of the run (T = ``profile.steps``)
    eta0 : (10,) initial state (see :func:`plant_of`)
    plant_cfg : the drive it acts on (default ``cfg``): model-mismatch studies
    eta0_scale : see :func:`plant_of`
    time_program : also time the controller's whole step in a C program without Python (where it has one):
        ``step_time_c_program``, per step the least of :data:`PROGRAM_RUNS` runs

    Returns
    -------
    :class:`~ocp.control.protocol.Trajectory`

    Raises :class:`~ocp.model.closed_loop.DivergedError` where the state leaves the physical envelope (the
    loop stops at the first non-finite state).
    """
    plant, start = plant_of(controller, cfg, profile, eta0, plant_cfg, eta0_scale)
    d = disturbance(profile, plant.drive)
    steps = d.shape[0]
    f = _plant_step(plant)
    eta = np.full((steps + 1, 10), np.nan)
    eta[0] = start
    u = np.zeros((steps, 2))
    step_time = np.zeros(steps)
    split = isinstance(controller, SplitController)
    latency = np.zeros(steps) if split else None
    controller.reset(eta[0], profile, plant)
    clock = time.perf_counter
    for t in range(steps):
        if split:
            t0 = clock()
            u[t] = controller.feedback(eta[t], d[t])
            t1 = clock()
            controller.prepare()
            t2 = clock()
            latency[t] = t1 - t0
        else:
            t0 = clock()
            u[t] = controller.step(eta[t], d[t])
            t2 = clock()
        step_time[t] = t2 - t0
        eta[t + 1] = f(eta[t], u[t], d[t])
        if not np.isfinite(eta[t + 1]).all():
            break
    check_envelope(plant, eta, d, u)
    out: Trajectory = {"eta": eta, "u": u, "d": d, "step_time": step_time,
                       "signals": np.asarray(signals_function(plant).map(steps)(eta[:-1].T, u.T, d.T)).T}
    if controller.in_c:
        out["step_time_c"] = step_time
    if latency is not None:
        out["step_time_feedback"] = latency
    out.update(controller.record())
    program = getattr(controller, "program", None)
    if time_program and program is not None and (p := program(out)) is not None:
        times = [codegen.time_in_c(p["function"], p["first"], p["inputs"], p["carry"], p["libs"])
                 for _ in range(PROGRAM_RUNS)]
        if times[0] is not None:
            out["step_time_c_program"] = np.min(times, axis=0)
    return out
