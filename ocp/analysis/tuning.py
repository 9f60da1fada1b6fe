"""Gain rules of ``docs/model.md`` and loop analysis of the PI cascade with python-control.

Each loop (current, DC link, speed) is analysed two ways, both discrete at h:

- **loop model** (:func:`loop_models`): the loop the gain rule designs for,
  block by block, each block discretised the way the code steps it
  (``c2d`` forward Euler for the plant and the current/DC integrators and
  filters, backward Euler for the speed integrator that uses ``xi_w+``):

  * current: PI ``|K_Pi| + |K_Ii|/s`` per axis on ``1/(L s + R)``, written in
    dq with the frame rotation of the code (the cross-coupling ``w_g L``
    moves the double pole of the rule apart, so a per-axis SISO model would
    not match the exact poles);
  * DC link: ``(|K_Pv| + |K_Iv|/s) w_e/(s + w_e)`` on ``1/(C s)`` (power
    balance ``C dv_dc/dt = i_dc - ...`` with an ideal current loop), plus the
    load feed-forward: ``i_ff = tau_m w / v_dc`` divides by ``v_dc``, so it
    acts as a further proportional gain ``P_m / v_ref^2`` (0.22 A/V at full
    load, as large as ``K_Pv``) through ``w_f/(s + w_f)``. Without it the
    model misses the slow DC pole near 2.8 rad/s;
  * speed: ``K_Pw + K_Iw/s`` on ``1/(M s + D)``.

  These give the design view: margins, crossover and reference-step figures
  next to the targets ``w_d``, ``zeta`` of the rules.
- **exact loop** (:func:`exact_loops`): the linearised dq closed loop of
  :mod:`ocp.analysis.linearize` broken at the loop's actuator signal, all other loops
  closed (loop at a time): current at the d (and q) current measurement of
  the PI, with the DC loop opened since it acts through the current loop
  (also reported: at the modulation ``m_d`` with every loop closed), DC at
  ``i_dc`` where it sets ``P* = i_dc v_ref``, speed at the shaft torque.
  If the closed loop is ``x+ = A_o x + b s`` with the signal ``s = c x``, the
  loop gain with the negative-feedback sign of python-control is
  ``L = -c (zI - A_o)^-1 b`` and ``feedback(L, 1)`` has the exact poles.
  These are authoritative (margins, and stability for ``afe tune --check``).

Closed-loop eigenvalues are assigned to a loop by participation factors over
the states of that loop; that names the loop of an unstable eigenvalue.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import control as ct
import numpy as np

from ocp.model.frames import rotation
from .linearize import DQ_STATES, Linearization, floquet_check, linearize_dq, plant_current_jacobian
from ocp.model.params import Config, ControllerParams, DriveParams, TuningTargets

__all__ = ["LOOPS", "LOOP_STATES", "gains_from_targets", "parse_loop_values", "targets_from_specs",
           "loop_models", "exact_loops", "loop_figures", "assign_loops", "Analysis", "analyse",
           "unstable_loops", "save_plots"]

LOOPS = ("current", "dc", "speed")
#: dq states that belong to each loop (for participation factors)
LOOP_STATES = {"current": ("i_d", "i_q", "xi_d", "xi_q"),
               "dc": ("v_dc", "i_dc", "e_f", "i_f"),
               "speed": ("w", "xi_w")}


# ---------------------------------------------------------------- gain rules

def gains_from_targets(targets: TuningTargets, drive: DriveParams, base: ControllerParams) -> ControllerParams:
    """The gain rules of the table of ``docs/model.md`` ('The base controller').

    Parameters
    ----------
    targets : bandwidths (rad/s), dampings and the design inductance l (H)
    drive : gives C (F) and M (kg m^2) of the rules, and v_ref (V) of the clamp
    base : the other controller fields (filters, limits) are kept from it

    Returns
    -------
    ``base`` with K_Pi, K_Ii, xi_i_max, K_Pv, K_Iv, K_Pw, K_Iw replaced.
    """
    t = targets
    wi, l = t.current_bw, t.current_l
    return replace(
        base,
        K_Pi=-2.0 * t.current_zeta * wi * l,
        K_Ii=-wi * wi * l,
        # the integrator may hold twice the DC voltage worth of correction
        xi_i_max=2.0 * drive.v_ref / (wi * wi * l * math.sqrt(2.0)),
        K_Pv=-2.0 * t.dc_zeta * t.dc_bw * drive.C,
        K_Iv=-t.dc_bw ** 2 * drive.C,
        K_Iw=t.speed_bw ** 2 * drive.M / 1.5 ** 2,
        K_Pw=(1.6 / 1.5) * t.speed_zeta * t.speed_bw * drive.M,
    )


_BW = re.compile(r"^\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*(hz|rad/s)\s*$", re.IGNORECASE)


def parse_loop_values(spec: str, what: str) -> dict[str, float]:
    """Parse ``loop=value,...`` for ``what`` in ``{"bandwidth", "damping"}``.

    Bandwidths need a unit, ``Hz`` or ``rad/s`` (``130Hz``, ``816.8rad/s``)
    and are returned in rad/s; dampings are plain numbers. Every value must
    be finite and positive; loops are :data:`LOOPS`, each at most once.

    Raises
    ------
    ValueError
        naming the malformed item, unknown loop (with the valid names) or value.
    """
    out: dict[str, float] = {}
    for item in spec.split(","):
        if "=" not in item:
            raise ValueError(f"--{what}: malformed item {item.strip()!r}; expected LOOP=VALUE, "
                             f"e.g. current=130Hz")
        loop, text = (s.strip() for s in item.split("=", 1))
        if loop not in LOOPS:
            raise ValueError(f"--{what}: unknown loop {loop!r}; valid loops: {', '.join(LOOPS)}")
        if loop in out:
            raise ValueError(f"--{what}: loop {loop!r} given twice")
        if what == "bandwidth":
            m = _BW.match(text)
            if m is None:
                raise ValueError(f"--bandwidth: {loop}={text!r} is malformed; give a number with unit Hz "
                                 f"or rad/s, e.g. {loop}=130Hz or {loop}=816.8rad/s")
            value = float(m.group(1)) * (2 * math.pi if m.group(2).lower() == "hz" else 1.0)
        else:
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"--damping: {loop}={text!r} is not a number") from None
        if not math.isfinite(value) or value <= 0:
            raise ValueError(f"--{what}: {loop}={text!r} must be finite and > 0")
        out[loop] = value
    return out


def targets_from_specs(base: TuningTargets, bandwidth: str | None, damping: str | None) -> TuningTargets:
    """``base`` with the loops named in the ``--bandwidth`` / ``--damping`` specs replaced."""
    changes: dict[str, float] = {}
    for loop, v in (parse_loop_values(bandwidth, "bandwidth") if bandwidth else {}).items():
        changes[f"{loop}_bw"] = v
    for loop, v in (parse_loop_values(damping, "damping") if damping else {}).items():
        changes[f"{loop}_zeta"] = v
    return replace(base, **changes)


# ---------------------------------------------------------------- loop models

def _current_model(cfg: Config) -> ct.StateSpace:
    """2x2 loop ``P K`` of the dq current PI, states ``[i_d, i_q, xi_d, xi_q]``.

    Plant as the code steps it, seen in the rotating frame:
    ``i+ = Rot(-w_g h) ((1 - h R/L) i + (h/L) v)`` with ``v`` the voltage
    beyond the feed-forward; controller ``v = -(|K_Pi| e + |K_Ii| xi)``,
    ``xi+ = xi + h e``.
    """
    p, c = cfg.drive, cfg.controller
    h = p.h
    rot = rotation(-p.w_grid * h)
    plant = ct.ss(rot * (1 - h * p.R / p.L), rot * (h / p.L), np.eye(2), np.zeros((2, 2)), h)
    pi = ct.ss(np.eye(2), h * np.eye(2), abs(c.K_Ii) * np.eye(2), abs(c.K_Pi) * np.eye(2), h)
    return ct.series(pi, plant)


def _siso(num: list[float], den: list[float], h: float, method: str = "euler") -> ct.StateSpace:
    """A continuous block ``num/den`` discretised at h, as a state space.

    State space, not a transfer function: products of polynomials with roots
    within 1e-4 of z = 1 lose their accuracy.
    """
    return ct.sample_system(ct.ss(ct.tf(num, den)), h, method=method)


def _dc_parts(cfg: Config) -> tuple[ct.StateSpace, ct.StateSpace, ct.StateSpace]:
    """Plant ``1/(C s)``, PI on the filtered error, and the feed-forward's v_dc gain (all discrete)."""
    p, c = cfg.drive, cfg.controller
    h = p.h
    plant = _siso([1.0], [p.C, 0.0], h)
    pi = _siso([abs(c.K_Pv), abs(c.K_Iv)], [1.0, 0.0], h) * _siso([c.w_e], [1.0, c.w_e], h)
    k_ff = p.tau_l * p.w_ref / p.v_ref ** 2  # d(tau_m w / v_dc)/d v_dc at full load, A/V
    ff = _siso([k_ff * c.w_f], [1.0, c.w_f], h)
    return plant, pi, ff


def _speed_parts(cfg: Config) -> tuple[ct.StateSpace, ct.StateSpace]:
    p, c = cfg.drive, cfg.controller
    plant = _siso([1.0], [p.M, p.D], p.h)
    # tau_m uses the updated integrator xi_w+ = xi_w + h e: backward Euler
    pi = _siso([c.K_Pw, c.K_Iw], [1.0, 0.0], p.h, method="backward_diff")
    return plant, pi


def _loop_at(a_cl: np.ndarray, b: np.ndarray, c: np.ndarray, h: float, name: str) -> ct.StateSpace:
    """Loop gain at a signal ``s = c x`` entering ``x+ = A_o x + b s`` (``a_cl = A_o + b c``).

    Returns ``L = -c (zI - A_o)^-1 b``: negative unity feedback of ``L``
    gives back ``a_cl``.
    """
    b, c = np.asarray(b, float).reshape(-1, 1), np.asarray(c, float).reshape(1, -1)
    return ct.ss(a_cl - b @ c, b, -c, 0.0, h, name=name)


def loop_models(cfg: Config) -> dict[str, dict[str, Any]]:
    """Per-loop design models: ``{loop: {"L": open loop, "T": reference step system}}``.

    The current entry is the d axis with the q axis closed (``T``: i_d* to
    i_d); ``"cl_poles"`` holds the discrete closed-loop poles of each model.
    """
    h = cfg.drive.h
    cur = _current_model(cfg)
    a_cl = np.asarray(cur.A - cur.B @ cur.C)  # D = 0: the plant is strictly proper
    l_cur = _loop_at(a_cl, cur.B[:, 0], -cur.C[0, :], h, "current_model")
    t_cur = ct.feedback(cur, np.eye(2))[0, 0]
    plant_v, pi_v, ff_v = _dc_parts(cfg)
    l_dc = ct.series(ct.parallel(pi_v, ff_v), plant_v)
    # v_ref enters the PI only; the feed-forward acts on the measured v_dc
    t_dc = ct.feedback(ct.series(pi_v, ct.feedback(plant_v, ff_v)), 1)  # v_ref enters the PI only, not the feed-forward
    plant_w, pi_w = _speed_parts(cfg)
    l_w = ct.series(pi_w, plant_w)
    t_w = ct.feedback(l_w, 1)
    return {
        "current": {"L": l_cur, "T": t_cur, "cl_poles": np.linalg.eigvals(a_cl)},
        "dc": {"L": l_dc, "T": t_dc, "cl_poles": ct.feedback(l_dc, 1).poles()},
        "speed": {"L": l_w, "T": t_w, "cl_poles": t_w.poles()},
    }


def exact_loops(cfg: Config, lin: Linearization) -> dict[str, ct.StateSpace]:
    """Loop gains of the exact linearisation, each broken at one signal, the others closed.

    Keys: ``current`` / ``current_q`` (the d / q current as the current PI
    measures it, with the DC loop opened at ``i_dc`` so that ``i*`` is held:
    the inner loop of the cascade on its own), ``current_m`` (the modulation ``m_d``: this opens the DC
    loop too, which acts through it), ``dc`` (``i_dc`` in ``P*``), ``speed``
    (shaft torque). See the module docstring.
    """
    a, h = lin.A, lin.sys.dt
    eye = np.eye(10)
    i_d, i_q, k = DQ_STATES.index("i_d"), DQ_STATES.index("i_q"), DQ_STATES.index("i_dc")
    # i_dc+ = i_dc + h(...): its own coefficient 1 is the integrator, the rest of
    # its column is the path through P* = i_dc v_ref
    b_dc = a[:, k] - eye[k]
    # the current enters the next state through the plant and through the PI;
    # only the PI path is the current loop's feedback. The DC loop acts through
    # the current loop, so it is opened (i* held) as usual for an inner loop.
    through_pi = a[:, [i_d, i_q]] - plant_current_jacobian(cfg, lin.z)
    # holding i* means holding P*: every state's path into it is cut. b_dc / dP*/di_dc is the column of P*
    # (i_dc enters the other states through P* only), the row of the p_ref output is its feedback. For the
    # paper's cascade P* = i_dc v_ref, the row is v_ref e_k and this removes the i_dc path alone; with the
    # load-power feedforward (controller.K_ff) P* also reads i_f and, through i_ff, w, v_dc and xi_w.
    p_row = lin.row("p_ref")
    # without its P* path i_dc acts on nothing: drop the state, not just the path
    keep = [j for j in range(10) if j != k]
    a_inner = (a - np.outer(b_dc, p_row / p_row[k]))[np.ix_(keep, keep)]
    return {
        "current": _loop_at(a_inner, through_pi[keep, 0], eye[i_d][keep], h, "current_exact"),
        "current_q": _loop_at(a_inner, through_pi[keep, 1], eye[i_q][keep], h, "current_q_exact"),
        "current_m": _loop_at(a, lin.column("u_d"), lin.row("mb_d"), h, "current_m_exact"),
        "dc": _loop_at(a, b_dc, eye[k], h, "dc_exact"),
        # tau_l enters only the shaft, as -tau_m does
        "speed": _loop_at(a, -lin.column("tau_l"), lin.row("tau_m"), h, "speed_exact"),
    }


def _margins(loop: ct.LTI) -> tuple[Any, ...]:
    """Gain and phase margins with their crossovers (all of them) and ``min |1 + L|``.

    From the response on a dense grid up to Nyquist:

    The polynomial method of python-control is ill-conditioned here (poles
    of the slow loops lie within 1e-4 of z = 1), so the crossings are found
    on the frequency response, from 1e-3 rad/s to just below pi/h.
    """
    omega = np.logspace(-3, math.log10(0.999 * math.pi / loop.dt), 1500)
    resp = ct.frequency_response(loop, omega)
    mag, phase = np.abs(resp.complex).ravel(), np.unwrap(np.angle(resp.complex).ravel())
    gm, pm, _, wpc, wgc, _ = ct.stability_margins((mag, np.degrees(phase), omega), returnall=True)
    return gm, pm, wpc, wgc, np.abs(1.0 + resp.complex.ravel()).min()


def _step(sys: ct.LTI, points: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Unit-step response of a stable discrete SISO system, exact at every ``k``-th step.

    The horizon is 8 time constants of the slowest pole that the step
    excites visibly (its mode's share of the response above 1e-4: modes of the
    other loops that the step leaves alone do not count), settled well within
    2 %; for a constant input ``x+k = A^k x + (sum_j A^j) B``, so the slow
    loops need no 10^5-step simulation.
    """
    ss = ct.ss(sys)
    a, b, c, d = (np.asarray(m, dtype=float) for m in (ss.A, ss.B, ss.C, ss.D))
    lam, v = np.linalg.eig(a)
    share = np.abs((c @ v).ravel() * np.linalg.solve(v, b).ravel() / (1.0 - lam))
    seen = share > 1e-4 * share.max()
    slowest = max(float(np.abs(np.log(np.abs(lam[seen]))).min()), 1e-9)  # per step
    total = int(min(8.0 / slowest, 1e6)) + 1
    k = max(1, total // points)
    ak = np.linalg.matrix_power(a, k)
    bk = sum(np.linalg.matrix_power(a, j) for j in range(k)) @ b if k > 1 else b
    x = np.zeros((a.shape[0], 1))
    y = []
    for _ in range(total // k + 1):
        y.append(float((c @ x + d).item()))
        x = ak @ x + bk
    return np.arange(len(y)) * k * ss.dt, np.array(y)


def loop_figures(loop: ct.LTI, step_sys: ct.LTI | None = None) -> dict[str, Any]:
    """Margins, crossovers and step figures of a discrete loop gain ``L``.

    Returns
    -------
    dict:

    - ``gain_margin``: factor by which the gain may grow (smallest margin
      above 1 at a phase crossover; None if there is none), with its
      ``phase_crossover_rad_s`` and ``gain_margin_db``;
    - ``gain_margin_lower``: factor below 1 to which the gain may shrink
      (conditionally stable loops, e.g. a PI around an integrator, or an
      open loop that is itself unstable; None if there is none);
    - ``phase_margin_deg`` (smallest over the gain crossovers) at
      ``gain_crossover_rad_s`` (the highest crossover: the loop's bandwidth);
    - ``stability_margin`` (min ``|1 + L|``) and ``peak_sensitivity`` (1/that);
    - ``open_loop_unstable_poles`` and ``closed_loop_stable``;
    - ``step``: ``rise_time_s``, ``overshoot_pct``, ``settling_time_s`` (2 %) of
      ``step_sys`` or, when None, of ``feedback(L, 1)``.
    """
    gm, pm, wpc, wgc, sm = _margins(loop)
    gm, pm, wpc, wgc = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (gm, pm, wpc, wgc))
    up, low = gm > 1.0, gm < 1.0
    closed = ct.feedback(loop, 1)
    stable = bool(np.all(np.abs(closed.poles()) < 1.0))
    out: dict[str, Any] = {
        "gain_margin": float(gm[up].min()) if up.any() else None,
        "gain_margin_db": float(20 * np.log10(gm[up].min())) if up.any() else None,
        "phase_crossover_rad_s": float(wpc[up][gm[up].argmin()]) if up.any() else None,
        "gain_margin_lower": float(gm[low].max()) if low.any() else None,
        "phase_margin_deg": float(pm.min()) if pm.size else None,
        "gain_crossover_rad_s": float(wgc.max()) if wgc.size else None,
        "stability_margin": float(sm),
        "peak_sensitivity": float(1.0 / sm) if sm > 0 else None,
        "open_loop_unstable_poles": int(np.sum(np.abs(loop.poles()) > 1.0 + 1e-9)),
        "closed_loop_stable": stable,
    }
    if stable:
        t, y = _step(closed if step_sys is None else step_sys)
        info = ct.step_info(y, timepts=t)
        out["step"] = {"rise_time_s": float(info["RiseTime"]), "overshoot_pct": float(info["Overshoot"]),
                       "settling_time_s": float(info["SettlingTime"])}
    return out


# ---------------------------------------------------------------- eigenvalues

def assign_loops(a: np.ndarray) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Eigenvalues of ``a`` and the loop each belongs to by participation factors.

    Returns
    -------
    eigenvalues (n,), loop name per eigenvalue, and the (n, len(LOOPS)) share
    of each loop in the participation of each eigenvalue (rows sum to 1).
    """
    ev, right = np.linalg.eig(a)
    left = np.linalg.inv(right)  # rows: left eigenvectors normalised to w' v = 1
    part = np.abs(right * left.T)  # part[k, i]: participation of state k in mode i
    share = np.array([[part[[DQ_STATES.index(s) for s in LOOP_STATES[lp]], i].sum() for lp in LOOPS]
                      for i in range(len(ev))])
    share /= share.sum(axis=1, keepdims=True)
    return ev, [LOOPS[j] for j in share.argmax(axis=1)], share


def _pole(z: complex, h: float) -> dict[str, float]:
    """A discrete pole as ``|z|`` and the equivalent s-plane ``w_n`` (rad/s) and ``zeta``."""
    s = np.log(complex(z)) / h
    wn = abs(s)
    return {"re": float(np.real(z)), "im": float(np.imag(z)), "abs": float(abs(z)),
            "wn_rad_s": float(wn), "zeta": float(-s.real / wn) if wn > 0 else 1.0}


def _match(model_poles: np.ndarray, exact: np.ndarray) -> float:
    """Largest distance in the z plane from a model pole to the nearest exact eigenvalue."""
    return float(max(np.abs(exact - p).min() for p in model_poles))


# ---------------------------------------------------------------- the analysis

@dataclass(frozen=True)
class Analysis:
    """Everything :func:`analyse` computes: the report and the systems for plots."""

    report: dict[str, Any]
    lin: Linearization
    models: dict[str, dict[str, Any]]
    exact: dict[str, ct.StateSpace]


def _targets(t: TuningTargets) -> dict[str, dict[str, float]]:
    return {"current": {"wd_rad_s": t.current_bw, "zeta": t.current_zeta, "l_H": t.current_l},
            "dc": {"wd_rad_s": t.dc_bw, "zeta": t.dc_zeta},
            "speed": {"wd_rad_s": t.speed_bw, "zeta": t.speed_zeta}}


def analyse(cfg: Config, floquet: bool = True) -> Analysis:
    """Linearise at the operating point and analyse each loop.

    Parameters
    ----------
    cfg : configuration (its controller gains are analysed, its tuning
        section gives the design targets shown next to the figures)
    floquet : also compute the Poincare map and its check (a few ms more)

    Returns
    -------
    Analysis whose ``report`` (JSON-able) has ``eigenvalues`` (with loop,
    ``|z|``, ``w_n``, ``zeta``), ``max_abs_eigenvalue``, ``stable``,
    ``floquet``, and per loop ``targets``, ``model`` and ``exact`` figures
    (:func:`loop_figures`), the closed-loop poles of the exact model
    assigned to the loop, and ``model_pole_mismatch`` (z plane).
    """
    h = cfg.drive.h
    lin = linearize_dq(cfg)
    ev, owner, share = assign_loops(lin.A)
    order = np.argsort(-np.abs(ev), kind="stable")
    eigen = [{**_pole(ev[i], h), "loop": owner[i], "share": float(share[i].max())} for i in order]
    models, exact = loop_models(cfg), exact_loops(cfg, lin)
    targets = _targets(cfg.tuning)
    loops: dict[str, Any] = {}
    for lp in LOOPS:
        mine = np.array([ev[i] for i in range(len(ev)) if owner[i] == lp])
        entry = {"targets": targets[lp],
                 "model": loop_figures(models[lp]["L"], models[lp]["T"]),
                 "exact": loop_figures(exact[lp]),
                 "model_poles": [_pole(z, h) for z in models[lp]["cl_poles"]],
                 "exact_poles": [_pole(z, h) for z in mine],
                 "model_pole_mismatch": _match(models[lp]["cl_poles"], ev)}
        if lp == "current":
            entry["exact_q"] = loop_figures(exact["current_q"])
            entry["exact_at_modulation"] = loop_figures(exact["current_m"])
        loops[lp] = entry
    max_abs = float(np.abs(ev).max())
    report = {"operating_point": dict(zip(DQ_STATES, lin.z.tolist())),
              "max_abs_eigenvalue": max_abs, "stable": max_abs < 1.0, "eigenvalues": eigen,
              "loops": loops}
    if floquet:
        report["floquet"] = floquet_check(cfg, lin)
    return Analysis(report=report, lin=lin, models=models, exact=exact)


def unstable_loops(analysis: Analysis) -> list[str]:
    """Loops owning an eigenvalue on or outside the unit circle, most unstable first."""
    out: list[str] = []
    for e in analysis.report["eigenvalues"]:  # sorted by decreasing |z|
        if e["abs"] >= 1.0 and e["loop"] not in out:
            out.append(e["loop"])
    return out


def save_plots(analysis: Analysis, out: Path) -> list[Path]:
    """Bode plots of each loop (model and exact) and the pole-zero map; returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    nyquist = math.pi / analysis.lin.sys.dt
    for lp in LOOPS:
        model, exact = analysis.models[lp]["L"], analysis.exact[lp]
        plt.figure(figsize=(7, 6))
        ct.bode_plot([model, exact], omega_limits=(1e-2, 0.99 * nyquist), omega_num=2000,
                     label=[f"{lp} model", f"{lp} exact (loop at a time)"],
                     title=f"{lp} loop gain L (discrete, h = {analysis.lin.sys.dt:g} s)")
        path = out / f"bode_{lp}.png"
        plt.savefig(path, dpi=110)
        plt.close("all")
        paths.append(path)
    plt.figure(figsize=(6, 6))
    closed = analysis.lin.sys[["w"], ["tau_l"]]
    ct.pole_zero_plot(closed, title="closed loop (dq, tau_l -> w): poles = eigenvalues")
    path = out / "pzmap.png"
    plt.savefig(path, dpi=110)
    plt.close("all")
    paths.append(path)
    return paths
