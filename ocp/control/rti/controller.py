"""The RTI NMPC as a split controller of the closed-loop driver (:class:`Rti`), causal or oracle."""

from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np

from ocp.control.grid_predictor import synchronised
from ocp.control.protocol import Program, Trajectory
from ocp.model.params import Config
from ocp.model.scenarios import Profile, disturbance
from ocp.runtime import codegen

from .phases import rti_functions
from .qp import NU

__all__ = ["Rti", "make_mpc_rti", "make_mpc_rti_oracle"]


class _Phase:
    """One phase function on the C path (its buffers through ``ctypes``) or on CasADi's virtual machine."""

    def __init__(self, f: ca.Function, so: Any):
        self._cf = codegen.CFunction(f, so) if so is not None else None
        self._f = f

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if self._cf is None:
            return [np.asarray(v).ravel() for v in self._f(*args)] if self._f.n_out() > 1 else \
                [np.asarray(self._f(*args)).ravel()]
        for buf, a in zip(self._cf.inputs, args):
            buf[:] = a
        # generated code returns early on a failed QP (error_on_fail does not reach it): the output buffers
        # then hold the last call's values, which must not pass for this step's
        if self._cf() != 0:
            raise RuntimeError(f"{self._f.name()} failed in generated C")
        return [o.copy() for o in self._cf.outputs]


class Rti:
    """The RTI NMPC as a split controller (:class:`ocp.control.protocol.SplitController`).

    Parameters
    ----------
    cfg : the model it predicts with (``cfg.rti``)
    oracle : predict with the true future disturbance of the drive it acts on
    horizon : overrides ``cfg.rti.horizon``
    path : ``"c"`` (generated C through ctypes), ``"python"`` (the CasADi Functions) or ``"auto"`` (C when
        compiled, else Python)
    """

    cascade = None

    def __init__(self, cfg: Config, oracle: bool, horizon: int | None = None, path: str = "auto"):
        if path not in ("auto", "c", "python"):
            raise ValueError(f"path = {path!r} is invalid: must be 'auto', 'c' or 'python'")
        fns = rti_functions(cfg, oracle, horizon)
        if path == "c" and not fns.compiled:
            raise RuntimeError("the C path needs a C compiler (and rti.codegen = true)")
        self.cfg, self.fns = cfg, fns
        self.in_c = bool(fns.compiled) and path != "python"
        so = fns.compiled if self.in_c else {}
        self._feedback = _Phase(fns.feedback, so.get("rti_feedback"))
        self._prepare = _Phase(fns.prepare, so.get("rti_prepare"))

    def reset(self, eta0: np.ndarray, profile: Profile, plant: Config) -> None:
        """A cold start at the first measurement; the oracle reads the future of ``plant``'s disturbance (its
        grid may be off the model's V_g, f_grid), the causal controller starts its sequence estimator
        (synchronised to the grid before the start)."""
        n = self.fns.horizon
        self._future = disturbance(dataclasses.replace(profile, steps=profile.steps + n + 1), plant.drive) \
            if self.fns.oracle else None
        self._estimator = synchronised(self.cfg, profile, plant.drive)
        self._refit = self.cfg.predictor.min_fit  # the steps after an event whose estimate is a new kind
        self._ok = np.zeros(profile.steps, dtype=bool)
        self._d_ins: list[np.ndarray] = []  # the C program's input besides the measured state
        self._mem = self._mem0 = self._sol = None
        self._t = 0

    def feedback(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``u`` (2,) from the measurement and the QP prepared at the last step (0 on a fallback)."""
        t = self._t
        seq = self._estimator.update(d)
        d_in = self.fns.d_in(self._future, seq, t, fresh=t > 0 and self._estimator.since_event <= self._refit)
        if self._mem is None:
            self._mem = self._mem0 = np.asarray(self.fns.init(eta, d_in)).ravel()
        self._eta, self._d_in = np.array(eta, dtype=float), d_in
        self._d_ins.append(d_in)
        try:
            u, self._sol, checks = self._feedback(eta, d_in, self._mem)
        except RuntimeError:  # the QP failed (generated C) or its plugin refused the data (Python): fallback, cold start
            self._sol = None
            return np.zeros(NU)
        self._ok[t] = checks[0] > 0.5
        return u

    def prepare(self) -> None:
        """The next step's QP (after a refused QP: a cold start at the last measurement)."""
        if self._sol is None:
            self._mem = np.asarray(self.fns.init(self._eta, self._d_in)).ravel()
        else:
            self._mem = self._prepare(self._eta, self._d_in, self._sol)[0]
        self._t += 1

    def step(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """:meth:`feedback` then :meth:`prepare`."""
        u = self.feedback(eta, d)
        self.prepare()
        return u

    def record(self) -> dict[str, np.ndarray]:
        """``solver_success`` (T,) bool (False: the QP failed or the fallback held, ``u = 0`` applied) and
        ``c_path`` (bool, 0-d)."""
        return {"solver_success": self._ok, "c_path": np.array(self.in_c)}

    def program(self, traj: Trajectory) -> Program | None:
        """The run's whole steps (``rti_step``, its memory carried) for timing in a C program; None off the C
        path."""
        if not self.in_c or not self._d_ins:
            return None
        eta = traj["eta"]
        return Program(function=self.fns.step, first=[eta[0], self._d_ins[0], self._mem0],
                       inputs=[[eta[t], d] for t, d in enumerate(self._d_ins[1:], 1)], carry=[(1, 2)],
                       libs=self.fns.libs)


def make_mpc_rti(cfg: Config, *, path: str = "auto", **_: Any) -> Rti:
    """Causal RTI NMPC (grid voltage predicted from its estimated sequences)."""
    return Rti(cfg, oracle=False, path=path)


def make_mpc_rti_oracle(cfg: Config, *, path: str = "auto", **_: Any) -> Rti:
    """Oracle RTI NMPC (knows the future grid voltage)."""
    return Rti(cfg, oracle=True, path=path)
