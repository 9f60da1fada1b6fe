"""What a controller is to the closed-loop driver (:mod:`ocp.control.driver`), and what a run returns.

A controller is made from the model configuration it knows; the driver
resets it at the start of a run and asks it for the offset ``u`` once per
sampling period, given what a drive measures at that step: the state and
the disturbance ``d_t = [tau_l, v_g_alpha, v_g_beta]``. It never sees the
plant, the future or the driver's clock. A real-time controller may split
its step, as an RTI does (acados' feedback and preparation phases): the
driver then times the feedback phase alone as its latency.
"""

from __future__ import annotations

from typing import Any, Protocol, TypedDict, runtime_checkable

import numpy as np

from ocp.model.params import Config, ControllerParams
from ocp.model.scenarios import Profile

__all__ = ["Controller", "SplitController", "Program", "Trajectory"]


@runtime_checkable
class Controller(Protocol):
    """One controller of the closed loop.

    Attributes
    ----------
    cascade : the gains of the PI cascade it acts on, where they are not its model's (a tuned cascade, or a
        plug-in trained on one); None otherwise. The driver then runs the plant with these gains from
        their operating point at the profile's load.
    in_c : True when :meth:`step` runs generated C (the driver reports its times also as ``step_time_c``)
    """

    cascade: ControllerParams | None
    in_c: bool

    def reset(self, eta0: np.ndarray, profile: Profile, plant: Config) -> None:
        """Start a run from the measured state ``eta0`` (10,). ``profile`` gives the run's length; only an
        oracle (``causal = False`` in the registry) may read its future from ``profile`` and ``plant``."""

    def step(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The offset ``u`` (2,) per unit for the measured state ``eta`` (10,) and disturbance ``d`` (3,)."""

    def record(self) -> dict[str, np.ndarray]:
        """What it kept of the run besides ``u`` (e.g. ``solver_success`` (T,) bool), added to the trajectory."""


@runtime_checkable
class SplitController(Controller, Protocol):
    """A controller whose step is a feedback phase (measurement in, ``u`` out) then a preparation for the
    next step; :meth:`Controller.step` is the two in turn."""

    def feedback(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``u`` (2,) from the measurement, with what the last :meth:`prepare` left."""

    def prepare(self) -> None:
        """Everything for the next step that does not need its measurement."""


class Program(TypedDict):
    """A controller's whole step as one generated-C function, for timing it in a C program without Python
    (:func:`ocp.runtime.codegen.time_in_c`): ``function`` called with ``first`` (its inputs at step 0), then at
    each later step with ``inputs`` (those not carried), the outputs ``carry`` (output, input) fed back."""

    function: Any
    first: list[np.ndarray]
    inputs: list[list[np.ndarray]]
    carry: list[tuple[int, int]]
    libs: tuple[str, ...]


class Trajectory(TypedDict, total=False):
    """One closed-loop run (T steps).

    ``eta`` (T+1, 10) states; ``u`` (T, 2) offsets; ``d`` (T, 3) the plant's disturbance; ``signals``
    (T, len(SIGNALS)) of :mod:`ocp.model.closed_loop`; ``step_time`` (T,) s of each whole controller step;
    ``step_time_c`` (T,) s, the same where the step ran in generated C; ``step_time_feedback`` (T,) s of the
    feedback phase of a :class:`SplitController`; ``step_time_c_program`` (T,) s of its step in a C program;
    plus what :meth:`Controller.record` returns (``solver_success``, ``sigma``, ...).
    """

    eta: np.ndarray
    u: np.ndarray
    d: np.ndarray
    signals: np.ndarray
    step_time: np.ndarray
    step_time_c: np.ndarray
    step_time_feedback: np.ndarray
    step_time_c_program: np.ndarray
    solver_success: np.ndarray
    sigma: np.ndarray
