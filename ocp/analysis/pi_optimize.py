"""Fault-tuned PI gains: the barrier cost of :mod:`ocp.model.loss` minimised over the training faults.

The decision variables are log-multipliers ``theta`` of the starting values
(``cfg.controller``) of the gains of the chosen loops (:data:`LOOP_GAINS`:
current PI; DC-link PI with the corners of its error and feed-forward
filters; speed PI, left out by default, see :class:`OptimizeSettings`) and,
with ``feedforward``, of the load-power feedforward gain ``K_ff`` (from 1). The
current integrator's clamp ``xi_i_max`` follows ``1/|K_Ii|`` so that the
voltage it may hold stays the same.

Objective, each term per unit of its value at the start so that all are
near 1 there:

- ``J_train / J_train,0``: the mean barrier cost of :mod:`ocp.model.loss` over
  ``n_faults`` training faults (a seeded subset of ``fault_set(cfg, "train")``);
- ``rho sum_k relu(J_k / J_k,0 - 1)^2`` over ``k`` in {v_dc, w}: ``J_k`` is the
  mean squared per-unit deviation of ``v_dc`` from ``v_ref`` and of ``w`` from
  ``w_ref`` on a balanced grid with a load step (:func:`nominal_profile`): a
  candidate should not reject a nominal load step worse than the start.

The nominal step responses are kept by a constraint: every iterate is checked
before it is accepted (:func:`admissible`): dq eigenvalues inside the unit
circle, Floquet multipliers, a phase margin of at least ``pm_min`` on every
exact loop of :mod:`ocp.analysis.tuning`, and on every exact loop a step overshoot at
most ``overshoot_slack`` points above and a rise time at most ``rise_ratio``
times the start's (plus one step). A refused step is halved towards the last accepted point;
after ``max_halvings`` it is dropped and the step size halved. The result is
the accepted iterate with the lowest objective, so it is never unstable,
marginal or slower. Deterministic for a seed (a fixed fault subset; CasADi's
evaluation is sequential).

Gradients are exact: the closed loop of :mod:`ocp.model.closed_loop` (the same
equations, once) is built with the tuned gains as CasADi symbols, rolled out
with ``mapaccum`` over the horizon and ``map`` over the faults, and
differentiated by CasADi's AD (:func:`batch_cost`); Adam steps on ``theta``.
(The batched torch loop gives the same gradients, but eagerly it took
19 s per gradient of 33 faults over 2000 steps on the loaded 2-core machine,
CasADi 2.1 s.)
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace
from types import SimpleNamespace
from typing import Any, Callable

import casadi as ca
import numpy as np

from ocp.model.backends import CASADI
from ocp.model.closed_loop import I_A, I_B, step
from ocp.model.loss import stage_loss
from ocp.model.params import Config, ConfigError, ControllerParams
from ocp.model.pi_cascade import norm2
from ocp.model.scenarios import LoadStep, Profile, disturbance, fault_set
from .tuning import analyse, unstable_loops

__all__ = ["LOOP_GAINS", "TUNED", "OptimizeSettings", "nominal_profile", "gains_at", "admissible", "batch_cost",
           "OptimizeResult", "optimize_gains", "set_costs", "margin_rows"]

#: controller fields each loop's tuning may change (log-multipliers of the starting values); the DC
#: loop's include the corners of its error and feed-forward filters
LOOP_GAINS = {"current": ("K_Pi", "K_Ii"), "dc": ("K_Pv", "K_Iv", "w_e", "w_f"), "speed": ("K_Pw", "K_Iw")}
#: every tunable field but the feedforward gain
TUNED = tuple(k for lp in ("speed", "dc", "current") for k in LOOP_GAINS[lp])


@dataclass(frozen=True)
class OptimizeSettings:
    """How :func:`optimize_gains` searches.

    Attributes
    ----------
    iterations : Adam steps
    lr : Adam step size on the log-multipliers (0.05: about 5 % per step)
    n_faults : training faults in the objective (seeded subset of the 300)
    seed : picks the subset
    rho : weight of the nominal-tracking penalty
    pm_min : smallest accepted phase margin on every exact loop, deg
    max_halvings : step halvings towards the last accepted point before the step size is halved
    feedforward : also tune ``K_ff`` (starting from 1)
    loops : the loops whose gains are tuned (:data:`LOOP_GAINS`). The default leaves the speed PI at its
        values: with the other gains tuned, tuning it as well did not lower the training cost (0.00183
        against 0.00167 with the paper's speed gains) and slowed its step (overshoot 11.6 -> 18.4 %)
    overshoot_slack : an accepted candidate's step overshoot on every exact loop is at most this many
        percentage points above the starting gains'
    rise_ratio : ... and its rise time at most this many times theirs, plus one step
    """

    iterations: int = 40
    lr: float = 0.05
    n_faults: int = 48
    seed: int = 0
    rho: float = 1000.0
    pm_min: float = 30.0
    max_halvings: int = 3
    feedforward: bool = False
    loops: tuple[str, ...] = ("dc", "current")
    overshoot_slack: float = 5.0
    rise_ratio: float = 1.25

    def __post_init__(self) -> None:
        for name in ("iterations", "n_faults", "max_halvings"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "max_halvings" else 1):
                raise ConfigError(f"{name} = {v!r} is invalid: must be an integer >= "
                                  f"{0 if name == 'max_halvings' else 1}")
        bad = [lp for lp in self.loops if lp not in LOOP_GAINS]
        if bad or not self.loops or len(set(self.loops)) != len(self.loops):
            raise ConfigError(f"loops = {self.loops!r} is invalid: name each of {', '.join(LOOP_GAINS)} at most "
                              f"once, at least one")
        for name in ("lr", "rho", "pm_min", "overshoot_slack", "rise_ratio"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} = {v!r} is invalid: must be a finite number > 0")

    @property
    def names(self) -> tuple[str, ...]:
        """The tuned fields, in the order of :data:`TUNED` (then ``K_ff``)."""
        chosen = {k for lp in self.loops for k in LOOP_GAINS[lp]}
        return tuple(k for k in TUNED if k in chosen) + (("K_ff",) if self.feedforward else ())


def nominal_profile(cfg: Config) -> Profile:
    """Balanced grid, load torque stepped to half its value on ``[h/10, h/2)`` of the horizon ``h``."""
    n = cfg.scenarios.horizon
    frac = 0.5 * cfg.drive.load_fraction
    return Profile(n, loads=(LoadStep(n // 10, n // 2, frac),), name="nominal_load_step")


def _start(c: ControllerParams, names: tuple[str, ...]) -> dict[str, float]:
    """The values ``theta = 0`` stands for (``K_ff`` starts at 1 when it is tuned)."""
    return {k: (1.0 if k == "K_ff" and c.K_ff == 0 else getattr(c, k)) for k in names}


def gains_at(c: ControllerParams, names: tuple[str, ...], theta: np.ndarray) -> ControllerParams:
    """``c`` with each of ``names`` scaled by ``exp(theta)`` (and ``xi_i_max`` by ``K_Ii0 / K_Ii``)."""
    start = _start(c, names)
    values = {k: start[k] * math.exp(float(t)) for k, t in zip(names, theta)}
    if "K_Ii" in values:
        values["xi_i_max"] = c.xi_i_max * c.K_Ii / values["K_Ii"]
    return replace(c, **values)


def admissible(cfg: Config, pm_min: float = 30.0, steps: tuple[dict[str, dict[str, Any]], float, float] | None = None
               ) -> list[str]:
    """Why the gains of ``cfg`` are refused (empty when accepted).

    Each reason names the loop: an eigenvalue of the dq closed loop on or
    outside the unit circle (:func:`ocp.analysis.tuning.unstable_loops`), a Floquet
    multiplier of the 80-step Poincare map at or beyond 1, no equilibrium, or a
    phase margin below ``pm_min`` (deg) on an exact loop (``current``,
    ``current_q``, ``dc``, ``speed``). With ``steps = (rows, slack, ratio)``
    (``rows`` of :func:`margin_rows` for the reference gains) also a step
    overshoot more than ``slack`` percentage points above the reference's, or a
    rise time more than ``ratio`` times its plus one step ``h`` (a sampled step
    rises in whole steps: the current loop's in three).
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            a = analyse(cfg)
    except ValueError as exc:  # no equilibrium near the nominal one
        return [f"no operating point ({exc})"]
    reasons = [f"{lp} loop unstable (|eig| >= 1)" for lp in unstable_loops(a)]
    fl = a.report.get("floquet", {})
    if fl.get("multiplier_max_abs", 0.0) >= 1.0:
        reasons.append(f"Floquet multiplier {fl['multiplier_max_abs']:.6g} >= 1")
    for lp, v in a.report["loops"].items():
        for kind, label in (("exact", lp), ("exact_q", f"{lp}_q")):
            if kind not in v:
                continue
            pm = v[kind]["phase_margin_deg"]
            if not v[kind]["closed_loop_stable"]:
                reasons.append(f"{label} loop unstable (exact loop)")
            elif pm is not None and pm < pm_min:
                reasons.append(f"{label} loop phase margin {pm:.1f} deg < {pm_min:g}")
    if steps is not None and not reasons:
        ref, slack, ratio = steps
        for label, row in margin_rows(a.report).items():
            r0 = ref[label]
            if row["overshoot_pct"] > r0["overshoot_pct"] + slack:
                reasons.append(f"{label} loop step overshoot {row['overshoot_pct']:.1f} % > "
                               f"{r0['overshoot_pct']:.1f} + {slack:g}")
            # a sampled step rises in whole steps (the current loop's in 3): one step more is allowed
            if row["rise_time_s"] > ratio * r0["rise_time_s"] + cfg.drive.h * (1 + 1e-9):
                reasons.append(f"{label} loop step rise time {row['rise_time_s']:.4g} s > {ratio:g} x "
                               f"{r0['rise_time_s']:.4g} + h")
    return reasons


class _Gains:
    """A :class:`ControllerParams` look-alike whose tuned gains are CasADi symbols (the others: floats)."""

    def __init__(self, base: ControllerParams, values: dict[str, Any]) -> None:
        self._base, self._values = base, values

    def __getattr__(self, name: str) -> Any:
        values = self.__dict__["_values"]
        return values[name] if name in values else getattr(self.__dict__["_base"], name)


def batch_cost(cfg: Config, names: tuple[str, ...], steps: int, batch: int) -> ca.Function:
    """Per-sample costs of the closed loop as a CasADi function of the log-multipliers, with its Jacobian.

    The cascade of :mod:`ocp.model.pi_cascade` evaluated with the gains ``names``
    as SX symbols (``start * exp(theta)``), the per-step cost accumulated as
    three more states, ``mapaccum`` over ``steps`` and ``map`` over ``batch``.

    Returns
    -------
    ``f(theta (n,), d (3, steps * batch), eta0 (10,)) -> (costs (3, batch), jac (3 batch, n))``:
    per sample (column) the mean over steps 1..T of the barrier cost of
    :mod:`ocp.model.loss` and of the squared per-unit deviations of ``v_dc`` and
    ``w``; ``jac`` is the Jacobian of ``costs`` (column-major) in ``theta``.
    Sample ``b`` is driven by the columns ``b steps .. (b+1) steps - 1`` of ``d``.
    """
    p, c = cfg.drive, cfg.controller
    n = len(names)
    start = _start(c, names)
    theta = ca.SX.sym("theta", n)
    values = {k: start[k] * ca.exp(theta[i]) for i, k in enumerate(names)}
    if "K_Ii" in values:
        values["xi_i_max"] = c.xi_i_max * c.K_Ii / values["K_Ii"]
    view = SimpleNamespace(drive=p, controller=_Gains(c, values), loss=cfg.loss)
    x, d = ca.SX.sym("x", 13), ca.SX.sym("d", 3)
    nxt, _ = step([x[k] for k in range(10)], [0.0, 0.0], [d[0], d[1], d[2]], view, CASADI)
    acc = [x[10] + stage_loss(nxt[1], norm2(CASADI, nxt[I_A], nxt[I_B]), view, CASADI),
           x[11] + (nxt[1] / p.v_ref - 1.0) ** 2,
           x[12] + (nxt[0] / p.w_ref - 1.0) ** 2]
    f = ca.Function("cost_step", [x, d, theta], [ca.vertcat(*nxt, *acc)])
    roll = f.mapaccum("cost_roll", steps).map(batch)
    th = ca.MX.sym("theta", n)
    dd = ca.MX.sym("d", 3, steps * batch)
    e0 = ca.MX.sym("eta0", 10)
    xs = roll(ca.repmat(ca.vertcat(e0, ca.DM.zeros(3)), 1, batch), dd, ca.repmat(th, 1, steps * batch))
    costs = xs[10:13, [steps * (b + 1) - 1 for b in range(batch)]] / steps
    return ca.Function("batch_cost", [th, dd, e0], [costs, ca.jacobian(ca.vec(costs), th)],
                       ["theta", "d", "eta0"], ["costs", "jac"])


@dataclass(frozen=True)
class OptimizeResult:
    """What :func:`optimize_gains` found.

    ``controller``: the accepted gains with the lowest objective; ``theta``
    their log-multipliers over ``names``; ``history``: one dict per
    iteration (objective terms, accepted, step size); ``objective0`` and
    ``objective``: at the paper's gains and at the result; ``seconds``: wall time.
    """

    controller: ControllerParams
    names: tuple[str, ...]
    theta: np.ndarray
    objective0: float
    objective: float
    history: list[dict[str, Any]] = field(default_factory=list)
    faults: tuple[int, ...] = ()
    seconds: float = 0.0


def optimize_gains(cfg: Config, settings: OptimizeSettings = OptimizeSettings(),
                   progress: Callable[[dict[str, Any]], None] | None = None) -> OptimizeResult:
    """Minimise the training barrier cost over the PI gains, keeping the nominal tracking (module docstring).

    Raises
    ------
    ConfigError if the starting gains (``cfg.controller``, with ``K_ff = 1`` when tuned) are refused
    by :func:`admissible`, or ``n_faults`` exceeds the training set.
    """
    from ocp.model.steady_state import operating_point

    t0 = time.perf_counter()
    s = settings
    names = s.names
    c0 = cfg.controller
    faults = fault_set(cfg, "train")
    if s.n_faults > len(faults):
        raise ConfigError(f"n_faults = {s.n_faults} is invalid: the training set has {len(faults)} faults")
    pick = tuple(sorted(np.random.default_rng(s.seed).choice(len(faults), s.n_faults, replace=False).tolist()))
    profiles = [faults[i] for i in pick] + [nominal_profile(cfg)]
    steps = cfg.scenarios.horizon
    d = np.hstack([disturbance(pr, cfg.drive).T for pr in profiles])
    eta0 = operating_point(cfg)
    fun = batch_cost(cfg, names, steps, len(profiles))

    def evaluate(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[train cost, nominal dv, nominal dw]`` (3,) and its Jacobian (3, n)."""
        costs, jac = fun(theta, d, eta0)
        costs = np.asarray(costs)
        jac = np.asarray(jac).reshape(len(profiles), 3, len(names))  # vec(costs) is column-major
        return (np.array([costs[0, :-1].mean(), costs[1, -1], costs[2, -1]]),
                np.vstack([jac[:-1, 0].mean(axis=0), jac[-1, 1], jac[-1, 2]]))

    theta = np.zeros(len(names))
    start_cfg = cfg.replace(controller=gains_at(c0, names, theta))
    refused = admissible(start_cfg, s.pm_min)
    if refused:
        raise ConfigError("the starting gains are refused: " + "; ".join(refused))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        steps = (margin_rows(analyse(start_cfg).report), s.overshoot_slack, s.rise_ratio)
    ref, _ = evaluate(theta)

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray, dict[str, float]]:
        v, jac = evaluate(theta)
        ratio = v / ref
        excess = np.maximum(ratio[1:] - 1.0, 0.0)
        obj = ratio[0] + s.rho * float(np.sum(excess ** 2))
        grad = jac[0] / ref[0] + s.rho * (2.0 * excess / ref[1:]) @ jac[1:]
        return obj, grad, {"train_cost": float(v[0]), "nominal_v": float(ratio[1]), "nominal_w": float(ratio[2]),
                           "objective": float(obj)}

    adam = _Adam(len(names), s.lr)
    best_theta, best_obj = theta.copy(), math.inf
    history: list[dict[str, Any]] = []
    for it in range(s.iterations):
        obj, grad, terms = objective(theta)
        if not math.isfinite(obj):
            raise FloatingPointError(f"the objective became {obj} at iteration {it} (theta {theta.tolist()})")
        if obj < best_obj:
            best_obj, best_theta = obj, theta.copy()
        last = theta.copy()
        theta = last + adam.step(grad)
        refused = []
        for _ in range(s.max_halvings + 1):
            refused = admissible(cfg.replace(controller=gains_at(c0, names, theta)), s.pm_min, steps)
            if not refused:
                break
            theta = 0.5 * (theta + last)
        if refused:
            theta = last
            adam.lr *= 0.5
        row = {"iteration": it, **terms, "lr": adam.lr, "refused": refused,
               "multipliers": dict(zip(names, np.exp(last).tolist()))}
        history.append(row)
        if progress is not None:
            progress(row)
    obj, _, _ = objective(theta)  # the last step's point
    if obj < best_obj:
        best_obj, best_theta = obj, theta.copy()
    return OptimizeResult(gains_at(c0, names, best_theta), names, best_theta, history[0]["objective"],
                          best_obj, history, pick, time.perf_counter() - t0)


class _Adam:
    """Adam (Kingma and Ba 2015) on a numpy vector; ``step(grad)`` returns the increment."""

    def __init__(self, n: int, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.lr, self.betas, self.eps = lr, betas, eps
        self.m, self.v, self.t = np.zeros(n), np.zeros(n), 0

    def step(self, grad: np.ndarray) -> np.ndarray:
        b1, b2 = self.betas
        self.t += 1
        self.m = b1 * self.m + (1 - b1) * grad
        self.v = b2 * self.v + (1 - b2) * grad * grad
        m_hat, v_hat = self.m / (1 - b1 ** self.t), self.v / (1 - b2 ** self.t)
        return -self.lr * m_hat / (np.sqrt(v_hat) + self.eps)


def set_costs(cfg: Config) -> dict[str, Any]:
    """Mean barrier cost of ``cfg``'s cascade over the training and held-out faults, and the test profile's metrics.

    CasADi path (:func:`ocp.model.closed_loop.simulate`), each run from the operating point of ``cfg``.

    Returns
    -------
    dict: ``train_cost`` (mean over ``fault_set(cfg, "train")``), ``heldout_cost`` (over ``"heldout"``),
    ``test`` (:func:`ocp.model.metrics.trajectory_metrics` of the test profile).
    """
    from ocp.model.closed_loop import simulate
    from ocp.model.metrics import trajectory_metrics
    from ocp.model.scenarios import test_profile
    from ocp.model.steady_state import operating_point

    eta0 = operating_point(cfg)

    def cost(profile: Profile) -> float:
        return trajectory_metrics(simulate(cfg, eta0, disturbance(profile, cfg.drive), with_signals=False),
                                  cfg)["cost"]

    return {"train_cost": float(np.mean([cost(pr) for pr in fault_set(cfg, "train")])),
            "heldout_cost": float(np.mean([cost(pr) for pr in fault_set(cfg, "heldout")])),
            "test": trajectory_metrics(simulate(cfg, eta0, disturbance(test_profile(cfg), cfg.drive)), cfg)}


def margin_rows(report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per exact loop of :func:`ocp.analysis.tuning.analyse`'s report: phase margin (deg), gain margin, crossover
    (rad/s), min ``|1 + L|`` and the step figures; keys ``current``, ``current_q``, ``dc``, ``speed``."""
    rows = {}
    for lp, v in report["loops"].items():
        for kind, label in (("exact", lp), ("exact_q", f"{lp}_q")):
            if kind in v:
                m = v[kind]
                rows[label] = {"phase_margin_deg": m["phase_margin_deg"], "gain_margin": m["gain_margin"],
                               "gain_crossover_rad_s": m["gain_crossover_rad_s"],
                               "stability_margin": m["stability_margin"], **m.get("step", {})}
    return rows
