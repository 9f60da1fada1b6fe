"""rPB on the CasADi benchmark: the trained REN and MLP rebuilt as CasADi expressions.

The weights of a checkpoint become constant matrices in CasADi SX
expressions of the same equations as :mod:`rpb.imc` (same input scaling,
same order of operations), and the IMC loop is closed around the benchmark's
own closed-loop function: the internal model is ``closed_loop_function(cfg)``
driven by the nominal grid voltage. :class:`RpbController` is the plug-in as
an :class:`ocp.control.protocol.Controller`: per step it updates the window
``sigma`` from the measured grid voltage (:func:`rpb.imc.make_window`) and
evaluates :func:`controller_function`, in generated C
(:mod:`ocp.runtime.codegen`; its weights are constants of the code, so the
cached library is keyed by them) or on CasADi's virtual machine; the driver
(:mod:`ocp.control.driver`) closes the loop around it as a drive would.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import torch

from ocp.control import driver
from ocp.control.protocol import Program, Trajectory
from ocp.model.closed_loop import closed_loop_function
from ocp.model.frames import rotate_by
from ocp.model.params import Config, ControllerParams
from ocp.model.scenarios import Profile, disturbance
from ocp.runtime import codegen

from .checkpoint import load_controller, load_model
from .imc import MLP_INPUTS, REN_MEASURED, RpbModel, input_scale, make_window, state_base

__all__ = ["SHIPPED", "ROBUST", "controller_function", "controller_c", "RpbController", "make_rpb", "make_rpb_robust",
           "run_rpb"]

#: the shipped controller, trained with the defaults (``afe train``), see rpb/checkpoints/paper.json
SHIPPED = Path(__file__).parent / "checkpoints" / "paper.safetensors"
#: the robust controller (issue 16), trained with rpb/checkpoints/robust.toml, see rpb/checkpoints/robust.json
ROBUST = Path(__file__).parent / "checkpoints" / "robust.safetensors"


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(torch.float64).numpy()


def _ren_mlp(model: RpbModel, cfg: Config, eta: ca.SX, hat: ca.SX, x: ca.SX, d: ca.SX, dn: ca.SX,
             sig: ca.SX) -> tuple[ca.SX, ca.SX]:
    """``(u (2), x_next (n))`` of M_2 * M_inf at one step, as CasADi expressions."""
    dq = cfg.rpb.inputs == "dq"
    c, s = dn[1] / cfg.drive.V_g, dn[2] / cfg.drive.V_g  # the nominal grid's angle (rpb.inputs = 'dq')

    def to_dq(a: ca.SX, b: ca.SX) -> list[ca.SX]:
        return list(rotate_by(a, b, c, -s)) if dq else [a, b]

    with torch.no_grad():
        m = model.ren.matrices()
    pre, D11, post = _np(m.pre), _np(m.D11), _np(m.post)
    n, q = model.ren.n_states, model.ren.n_neurons
    base = state_base(cfg)
    i_g, v_g = to_dq(eta[2], eta[3]), to_dq(d[1], d[2])
    meas = [eta[1], *i_g, *v_g]  # REN_MEASURED (in the nominal dq frame with rpb.inputs = 'dq')
    scale = input_scale(cfg, REN_MEASURED).tolist()
    ph = [eta[k] - hat[k] for k in range(10)]
    ph[2:4] = to_dq(ph[2], ph[3])
    ren_in = ca.vertcat(*[ph[k] / base[k] for k in range(10)],
                        *[sig * meas[k] * scale[k] for k in range(5)])
    b = ca.mtimes(ca.DM(pre), ca.vertcat(x, ren_in))
    ws: list[ca.SX] = []
    for i in range(q):
        v = b[i]
        for j in range(i):
            v = v + D11[i, j] * ws[j]
        ws.append(ca.tanh(v))
    out = ca.mtimes(ca.DM(post), ca.vertcat(x, *ws, ren_in))
    y, x_next = out[:2], out[2:2 + n]
    m_in = [*v_g, eta[1], *i_g, d[0]]  # MLP_INPUTS
    m_scale = input_scale(cfg, MLP_INPUTS).tolist()
    z = ca.vertcat(*[m_in[k] * m_scale[k] for k in range(6)])
    layers = model.mlp.params()
    for k, (W, bias) in enumerate(layers):
        z = ca.mtimes(ca.DM(_np(W)), z) + ca.DM(_np(bias))
        z = ca.tanh(z) if k == len(layers) - 1 else 1.0 / (1.0 + ca.exp(-z))
    u = y * z
    if cfg.rpb.window == "tolerant":
        u = sig * u  # exactly 0 while the window is shut (rpb.imc)
    if dq:
        u = ca.vertcat(*rotate_by(u[0], u[1], c, s))
    return u, x_next


def controller_function(model: RpbModel, cfg: Config) -> ca.Function:
    """``rpb(eta[10], hat[10], x[n], d[3], d_nom[3], sigma) -> (u[2], x_next[n], hat_next[10])``.

    What the controller computes at one step: the rPB offset, the REN's next
    state and the internal model's prediction of the next plant state.
    """
    n = model.ren.n_states
    eta, hat, x = ca.SX.sym("eta", 10), ca.SX.sym("hat", 10), ca.SX.sym("x", n)
    d, dn, sig = ca.SX.sym("d", 3), ca.SX.sym("d_nom", 3), ca.SX.sym("sigma")
    u, x_next = _ren_mlp(model, cfg, eta, hat, x, d, dn, sig)
    hat_next = closed_loop_function(cfg)(eta, u, dn)
    return ca.Function("rpb", [eta, hat, x, d, dn, sig], [u, x_next, hat_next],
                       ["eta", "hat", "x", "d", "d_nom", "sigma"], ["u", "x_next", "hat_next"])


def controller_c(model: RpbModel, cfg: Config) -> codegen.CFunction | None:
    """:func:`controller_function` as generated C behind ``ctypes``; None without a C compiler."""
    f = controller_function(model, cfg)
    so = codegen.compile_function(f)
    return None if so is None else codegen.CFunction(f, so)


class RpbController:
    """rPB as a controller (:class:`ocp.control.protocol.Controller`): its window, REN and MLP and its internal
    model, one step per call.

    Parameters
    ----------
    model : the trained REN and MLP
    cfg : the configuration it was trained with (its ``rpb`` window and its cascade's gains, which its
        internal model runs)
    cascade : the gains of the cascade it plugs into where they are not those of the run's model (the
        driver then runs the plant with them), else None
    path : ``"c"`` (generated C through ctypes), ``"python"`` (the CasADi Function) or ``"auto"`` (C when a
        compiler exists)

    The internal model's nominal disturbance ``d_nom`` is the profile's load torque and the nominal grid
    voltage (:func:`ocp.model.scenarios.disturbance` with ``nominal=True``), as in training.
    """

    def __init__(self, model: RpbModel, cfg: Config, cascade: ControllerParams | None = None, path: str = "auto"):
        if path not in ("auto", "c", "python"):
            raise ValueError(f"path = {path!r} is invalid: must be 'auto', 'c' or 'python'")
        self.cfg, self.cascade, self.n = cfg, cascade, model.ren.n_states
        self._f = controller_function(model, cfg)
        self._cf = controller_c(model, cfg) if path != "python" else None
        if path == "c" and self._cf is None:
            raise RuntimeError("the C path needs a C compiler")
        self.in_c = self._cf is not None

    def reset(self, eta0: np.ndarray, profile: Profile, plant: Config) -> None:
        """``hat_0 = eta0`` (the known initial state), a zero REN state, a shut window."""
        self._hat, self._x = np.array(eta0, dtype=float), np.zeros(self.n)
        self._d_nom = disturbance(profile, self.cfg.drive, nominal=True)
        self._window = make_window(self.cfg)
        self._sigma = np.zeros(profile.steps)
        self._t = 0

    def step(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``u`` (2,) from the measured state and disturbance; the internal model steps with it."""
        t, sigma = self._t, float(self._window.update(d[1:3]))
        self._sigma[t] = sigma
        self._t += 1
        if self._cf is None:
            u, self._x, self._hat = (np.asarray(v).ravel() for v in
                                     self._f(eta, self._hat, self._x, d, self._d_nom[t], sigma))
            return u
        cf = self._cf
        cf.inputs[0][:], cf.inputs[1][:], cf.inputs[2][:] = eta, self._hat, self._x
        cf.inputs[3][:], cf.inputs[4][:], cf.inputs[5][:] = d, self._d_nom[t], sigma
        cf()
        self._x, self._hat = cf.outputs[1].copy(), cf.outputs[2].copy()
        return cf.outputs[0].copy()

    def record(self) -> dict[str, np.ndarray]:
        """``sigma`` (T,): the window at each step."""
        return {"sigma": self._sigma}

    def program(self, traj: Trajectory) -> Program | None:
        """The run's controller calls (the REN state and the model's prediction carried from ``hat_0 = eta_0``
        and a zero REN state), for timing in a C program; None off the C path."""
        if not self.in_c:
            return None
        eta, d, dn, sigma = traj["eta"], traj["d"], self._d_nom, traj["sigma"][:, None]
        return Program(function=self._f, first=[eta[0], eta[0], np.zeros(self.n), d[0], dn[0], sigma[0]],
                       inputs=[[eta[t], d[t], dn[t], sigma[t]] for t in range(1, len(d))], carry=[(1, 2), (2, 1)],
                       libs=())


def make_rpb(cfg: Config, *, checkpoint: str | Path | None = None, model: RpbModel | None = None,
             path: str = "auto", **_: Any) -> RpbController:
    """``rpb``: the paper's plug-in from ``checkpoint`` (default :data:`SHIPPED`; ``model`` instead of a file),
    on ``cfg``'s cascade (it must match the checkpoint)."""
    return RpbController(model if model is not None else load_model(checkpoint if checkpoint is not None else SHIPPED,
                                                                    cfg), cfg, path=path)


def make_rpb_robust(cfg: Config, *, checkpoint: str | Path | None = None, path: str = "auto",
                    **_: Any) -> RpbController:
    """``rpb-robust``: the robust plug-in (:data:`ROBUST`, or ``checkpoint``) in the ``rpb`` and ``controller``
    configuration it was trained with (:func:`rpb.checkpoint.load_controller`), on its own cascade."""
    model, own = load_controller(checkpoint if checkpoint is not None else ROBUST, cfg)
    return RpbController(model, own, own.controller if own.controller != cfg.controller else None, path)


def run_rpb(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
            checkpoint: str | Path | None = None, model: RpbModel | None = None, path: str = "auto",
            time_program: bool = False) -> Trajectory:
    """rPB (:func:`make_rpb`) in closed loop on ``profile`` from ``eta0`` (:func:`ocp.control.driver.run`):
    ``sigma`` (T,) besides the trajectory."""
    return driver.run(make_rpb(cfg, checkpoint=checkpoint, model=model, path=path), cfg, profile, eta0,
                      plant_cfg=plant_cfg, time_program=time_program)
