"""rPB on the CasADi benchmark: the trained REN and MLP rebuilt as CasADi expressions.

The weights of a checkpoint become constant matrices in CasADi SX
expressions of the same equations as :mod:`rpb.imc` (same input scaling,
same order of operations), and the IMC loop is closed around the benchmark's
own closed-loop function: the plant is
``closed_loop_function(plant_cfg)`` driven by the real disturbance, the
internal model ``closed_loop_function(cfg)`` driven by the nominal grid
voltage. The rollout is one ``mapaccum`` over the augmented state
``z = [eta (10), hat (10), x_ren (n)]``. The window ``sigma`` is a causal
function of the measured grid voltage alone (:func:`rpb.imc.window`), so it
is computed before the rollout, step for step what an online evaluation
gives.

Generated C (:mod:`ocp.codegen`): :func:`controller_c` compiles
:func:`controller_function` (its weights are constants of the code, so the
cached library is keyed by them) and calls it through ``ctypes``;
:func:`rollout_c` closes the loop around it, step by step as a drive would.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import torch

from ocp import codegen
from ocp.closed_loop import closed_loop_function, signals_function
from ocp.params import Config
from ocp.scenarios import Profile, disturbance
from ocp.steady_state import initial_state

from .checkpoint import load_controller, load_model
from .imc import MLP_INPUTS, REN_MEASURED, RpbModel, input_scale, state_base, window

__all__ = ["SHIPPED", "ROBUST", "controller_function", "imc_step_function", "controller_c", "rollout_c", "run_rpb",
           "run_rpb_robust"]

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
        return [c * a + s * b, c * b - s * a] if dq else [a, b]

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
        u = ca.vertcat(c * u[0] - s * u[1], s * u[0] + c * u[1])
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


def imc_step_function(model: RpbModel, cfg: Config, plant_cfg: Config | None = None) -> ca.Function:
    """``imc(z[20+n], inp[7]) -> (z_next, u[2])`` with ``z = [eta, hat, x]``, ``inp = [d, d_nom, sigma]``."""
    n = model.ren.n_states
    z, inp = ca.SX.sym("z", 20 + n), ca.SX.sym("inp", 7)
    eta, hat, x = z[:10], z[10:20], z[20:]
    d, dn, sig = inp[:3], inp[3:6], inp[6]
    u, x_next, hat_next = controller_function(model, cfg)(eta, hat, x, d, dn, sig)
    eta_next = closed_loop_function(plant_cfg or cfg)(eta, u, d)
    return ca.Function("imc", [z, inp], [ca.vertcat(eta_next, hat_next, x_next), u], ["z", "inp"],
                       ["z_next", "u"])


def controller_c(model: RpbModel, cfg: Config) -> codegen.CFunction | None:
    """:func:`controller_function` as generated C behind ``ctypes``; None without a C compiler."""
    f = controller_function(model, cfg)
    so = codegen.compile_function(f)
    return None if so is None else codegen.CFunction(f, so)


def _step_times(ctrl: ca.Function, z: np.ndarray, inp: np.ndarray, n: int) -> np.ndarray:
    """Seconds per call of the controller function at each step of the trajectory."""
    out = np.empty(z.shape[0] - 1)
    for t in range(out.size):
        args = (z[t, :10], z[t, 10:20], z[t, 20:20 + n], inp[t, :3], inp[t, 3:6], inp[t, 6])
        t0 = time.perf_counter()
        ctrl(*args)
        out[t] = time.perf_counter() - t0
    return out


def _step_times_c(cf: codegen.CFunction, z: np.ndarray, inp: np.ndarray, n: int) -> np.ndarray:
    """Seconds per call of the C controller (inputs written into its buffers, call, ``u`` read)."""
    out = np.empty(z.shape[0] - 1)
    ins = cf.inputs
    for t in range(out.size):
        t0 = time.perf_counter()
        ins[0][:], ins[1][:], ins[2][:] = z[t, :10], z[t, 10:20], z[t, 20:20 + n]
        ins[3][:], ins[4][:], ins[5][:] = inp[t, :3], inp[t, 3:6], inp[t, 6]
        cf()
        cf.outputs[0].copy()
        out[t] = time.perf_counter() - t0
    return out


def rollout_c(model: RpbModel, cfg: Config, profile: Profile, eta0: np.ndarray,
              plant_cfg: Config | None = None) -> dict[str, np.ndarray] | None:
    """The IMC loop with the generated-C controller, one step at a time; None without a C compiler.

    Returns ``eta`` (T+1, 10), ``u`` (T, 2), the controller's inputs ``hat`` (T, 10) and ``x``
    (T, n) at each step, ``d``, ``d_nom`` (T, 3), ``sigma`` (T,) and ``step_time`` (T,) s (the C
    controller calls, through ``ctypes``), for comparison with the CasADi rollout of
    :func:`run_rpb` and with the torch step.
    """
    cf = controller_c(model, cfg)
    if cf is None:
        return None
    plant = closed_loop_function(plant_cfg or cfg)
    d = disturbance(profile, (plant_cfg or cfg).drive)
    d_nom = disturbance(profile, cfg.drive, nominal=True)
    sigma = window(d[:, 1:3], cfg)
    T = d.shape[0]
    eta = np.zeros((T + 1, 10))
    eta[0] = np.asarray(eta0, dtype=float).reshape(10)
    u = np.zeros((T, 2))
    hat, x = np.zeros((T, 10)), np.zeros((T, model.ren.n_states))
    step_time = np.zeros(T)
    cf.inputs[1][:] = eta[0]
    for t in range(T):
        hat[t], x[t] = cf.inputs[1], cf.inputs[2]
        t0 = time.perf_counter()
        cf.inputs[0][:] = eta[t]
        cf.inputs[3][:], cf.inputs[4][:], cf.inputs[5][:] = d[t], d_nom[t], sigma[t]
        cf()
        u[t] = cf.outputs[0]
        cf.swap(2, 1)  # x_next -> x
        cf.swap(1, 2)  # hat_next -> hat
        step_time[t] = time.perf_counter() - t0
        eta[t + 1] = np.asarray(plant(eta[t], u[t], d[t])).ravel()
    return {"eta": eta, "u": u, "hat": hat, "x": x, "d": d, "d_nom": d_nom, "sigma": sigma, "step_time": step_time}


def run_rpb(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
            checkpoint: str | Path | None = None, model: RpbModel | None = None,
            **_: Any) -> dict[str, np.ndarray]:
    """Simulate the benchmark with rPB on ``profile`` from ``eta0`` (the runner of ``afe simulate``).

    Parameters
    ----------
    cfg : the model the controller knows (must match the checkpoint)
    plant_cfg : the drive it acts on (default ``cfg``)
    checkpoint : a checkpoint file (default :data:`SHIPPED`); ignored when ``model`` is given

    Returns
    -------
    The dict of :func:`ocp.closed_loop.simulate` (``eta`` (T+1, 10), ``d``, ``u`` (T, 2),
    ``signals``) plus ``sigma`` (T,) and ``step_time`` (T,): the seconds of one
    call of :func:`controller_function` (REN, MLP and internal model; CasADi
    SX virtual machine, call overhead included) at each step, timed one call
    at a time on the states of this trajectory; with a C compiler also
    ``step_time_c`` (T,), the same calls of the generated C (:func:`controller_c`), and
    ``step_time_py``, the same as ``step_time``.
    """
    plant = plant_cfg or cfg
    if model is None:
        model = load_model(checkpoint if checkpoint is not None else SHIPPED, cfg)
    d = disturbance(profile, plant.drive)
    d_nom = disturbance(profile, cfg.drive, nominal=True)
    sigma = window(d[:, 1:3], cfg)
    T, n = d.shape[0], model.ren.n_states
    eta0 = np.asarray(eta0, dtype=float).reshape(10)
    z0 = np.concatenate([eta0, eta0, np.zeros(n)])
    inp = np.column_stack([d, d_nom, sigma])
    step = imc_step_function(model, cfg, plant)
    z_traj, u = step.mapaccum("imc_rollout", T)(z0, inp.T)
    z = np.vstack([z0, np.asarray(z_traj).T])
    u = np.asarray(u).T
    eta = z[:, :10]
    signals = np.asarray(signals_function(plant).map(T)(eta[:-1].T, u.T, d.T)).T
    step_time = _step_times(controller_function(model, cfg), z, inp, n)
    out = {"eta": eta, "d": d, "u": u, "signals": signals, "sigma": sigma, "step_time": step_time}
    cf = controller_c(model, cfg)
    if cf is not None:
        out.update(step_time_py=step_time, step_time_c=_step_times_c(cf, z, inp, n))
    return out


def run_rpb_robust(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
                   checkpoint: str | Path | None = None, eta0_scale: np.ndarray | None = None,
                   **_: Any) -> dict[str, np.ndarray]:
    """:func:`run_rpb` with the robust controller (:data:`ROBUST`, or ``checkpoint``), in the ``rpb`` and
    ``controller`` configuration it was trained with (:func:`rpb.checkpoint.load_controller`).

    On a cascade of its own (gains other than ``cfg``'s) the drive runs that
    cascade, on ``plant_cfg``'s drive, and starts from that cascade's operating
    point at the profile's load (``eta0`` gives way to it), times ``eta0_scale``
    (10,) per state where given (a perturbation check).
    """
    model, own = load_controller(checkpoint if checkpoint is not None else ROBUST, cfg)
    plant = (plant_cfg or cfg).replace(controller=own.controller)
    if own.controller != cfg.controller:
        eta0 = initial_state(plant, profile)
        eta0 = eta0 if eta0_scale is None else eta0 * eta0_scale
    return run_rpb(own, profile, eta0, plant_cfg=plant, model=model)
