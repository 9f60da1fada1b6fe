"""Real-time-iteration NMPC: C and Python paths agree, the QP fallback, and the first fault of the test profile."""

import dataclasses
from typing import Any

import numpy as np
import pytest

from ocp.runtime import codegen
from ocp.model.metrics import trajectory_metrics
from ocp.control import driver
from ocp.control.rti.controller import Rti
from ocp.control.rti.phases import rti_functions
from ocp.model.params import ConfigError, RtiParams
from ocp.model.scenarios import phase_drop

needs_cc = pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler: the Python path runs instead")


def _held(cfg, v_a: float) -> np.ndarray:
    """The causal RTI's ``d_in`` for a balanced grid whose vector is ``(v_a, 0)``, no event."""
    from ocp.control.grid_predictor import held_sequences

    return np.concatenate([held_sequences(np.array([0.0, v_a, 0.0]), cfg), [0.0]])


def mpc_rti_rollout(cfg, profile, eta0, *, oracle, path="auto", plant_cfg=None, time_program=False):
    """The RTI NMPC in closed loop through the driver."""
    return driver.run(Rti(cfg, oracle, path=path), cfg, profile, eta0, plant_cfg=plant_cfg, time_program=time_program)


def test_rti_settings_are_checked():
    with pytest.raises(ConfigError, match="rti.qp_solver"):
        RtiParams(qp_solver="clarabel")
    with pytest.raises(ConfigError, match="rti.codegen"):
        RtiParams(codegen=1)
    with pytest.raises(ConfigError, match="rti.moves = 5 is invalid with rti.qp_solver = 'hpipm'"):
        RtiParams(qp_solver="hpipm", horizon=10, moves=5)


def test_move_blocking_is_the_one_step_qp_with_each_move_held():
    """``rti.moves`` < horizon: the condensed QP in the block moves is the per-step QP with ``du = E dv``
    (``H_b = E' H E``, ``g_b = E' g``, ``A_b = A E``; rows and constants unchanged), and ``E`` holds a move in
    the frame rotating with the grid from its block's first step (one-step blocks: the identity)."""
    import casadi as ca

    from ocp.control.rti.qp import NU, NX, Layout, _prepare, block_lengths
    from ocp.model.per_unit import state_scale
    from ocp.model.params import Config
    from ocp.model.steady_state import operating_point

    cfg, n = Config(), 20
    rng = np.random.default_rng(0)
    z0 = operating_point(cfg) / state_scale(cfg)
    Z = z0[:, None] * (1 + 0.01 * rng.standard_normal((NX, n + 1)))
    U = 0.1 * rng.standard_normal((NU, n))
    th = cfg.drive.w_grid * cfg.drive.h * np.arange(n)
    D = np.vstack([np.full(n, cfg.drive.tau_l), 2500 * np.cos(th), 1500 * np.sin(th)])  # an unbalanced grid
    qps = {}
    for moves in (n, 10):
        lay = Layout(n, block_lengths(n, moves))
        sym = ca.MX.sym("Z", NX, n + 1), ca.MX.sym("U", NU, n), ca.MX.sym("D", 3, n), ca.MX.sym("f", 3)
        q = _prepare(cfg, lay, *sym)
        f = ca.Function("qp", list(sym), [q[k] for k in ("H", "g0", "A", "b0", "Ax", "Gx")])
        qps[moves] = lay, [np.asarray(v) for v in f(Z, U, D, [1.0, 0.0, cfg.drive.tau_l])]
    lay, (H, g, A, b0, Ax, Gx) = qps[n]
    lay_b, (Hb, gb, Ab, b0b, Axb, Gxb) = qps[10]
    E = lay_b.moves(cfg)
    assert lay_b.blocks == (1,) * 5 + (3,) * 5 and lay.moves(cfg).tolist() == np.eye(NU * n).tolist()
    assert np.allclose(E[NU * 6:NU * 7, NU * 5:NU * 6], [[np.cos(th[1]), -np.sin(th[1])], [np.sin(th[1]), np.cos(th[1])]])
    k, kb = NU * lay.nb, NU * lay_b.nb
    assert np.array_equal(b0, b0b) and np.array_equal(Ax, Axb)
    tol = 1e-12 * max(np.abs(H).max(), 1.0)
    assert np.abs(E.T @ H[:k, :k] @ E - Hb[:kb, :kb]).max() <= tol
    assert np.abs(E.T @ g[:k] - gb[:kb]).max() <= 1e-12 * np.abs(g).max()
    assert np.abs(A[:, :k] @ E - Ab[:, :kb]).max() <= 1e-12 * np.abs(A).max()
    assert np.abs(E.T @ Gx[:k] - Gxb[:kb]).max() <= 1e-12 * np.abs(Gx).max()


def test_a_stale_plan_over_the_modulation_limit_leaves_the_qp_feasible(cfg, eta0):
    """A guess whose |m_b + u| is far past m_max (as after a fault's clearance) and which the trust region
    cannot bring back in one step: every row of the QP is soft, so the QP is solved (no fallback), its step
    stays in the trust region and moves |u| down, and the modulation slack carries the rest."""
    ctl = rti_functions(cfg.replace(rti=dataclasses.replace(cfg.rti, codegen=False)), False)
    d = _held(cfg, 3150.0)
    _, sol, ok = ctl.feedback(eta0, d, ctl.init(eta0, d))
    sol = np.asarray(sol).ravel()
    n, nz = ctl.horizon, 10 * (ctl.horizon + 1)
    sol[nz:nz + 2 * n] = 3.0  # u = (3, 3) on every step: |m_b + u| about 6 m_max
    u, _, ok = ctl.feedback(eta0, d, ctl.prepare(eta0, d, sol))
    u = np.asarray(u).ravel()
    assert float(ok[0]) == 1.0
    assert np.all(u >= 3.0 - cfg.rti.trust_du - 1e-6) and np.all(u < 3.0 - 0.1)


@needs_cc
@pytest.mark.parametrize("oracle", [False, True])
def test_c_and_python_paths_give_the_same_u_over_a_fault(cfg, eta0, oracle):
    prof = phase_drop(400, 100, 300, 0.8)
    c = mpc_rti_rollout(cfg, prof, eta0, oracle=oracle, path="c")
    py = mpc_rti_rollout(cfg, prof, eta0, oracle=oracle, path="python")
    assert bool(c["c_path"]) and not bool(py["c_path"])
    assert np.abs(c["u"]).max() > 0.05  # it acts
    assert np.abs(c["u"] - py["u"]).max() <= 1e-9
    assert np.array_equal(c["solver_success"], py["solver_success"]) and c["solver_success"].mean() > 0.99


@needs_cc
def test_the_split_step_is_the_whole_step_and_its_feedback_phase_is_a_part_of_it(cfg, eta0):
    """Feedback then preparation (two compiled functions) give the whole step's ``u`` and memory bit for bit
    (``rti_step``, the function the C program times); the driver times the feedback phase (the latency) apart.
    Without ``rti.refresh`` the feedback phase calls the QP solver alone, the linearisation and the condensing
    are the preparation's (their times are a benchmark's figures, ``benchmarks/controllers.py``); with it the
    feedback holds them too, for the steps after a grid event."""
    prof = phase_drop(300, 100, 250, 0.8)
    ctl = Rti(cfg, False, path="c")
    tr = driver.run(ctl, cfg, prof, eta0)
    from ocp.runtime.codegen import CFunction

    whole = CFunction(ctl.fns.step, ctl.fns.compiled["rti_step"])
    p = ctl.program(tr)
    whole.inputs[0][:], whole.inputs[1][:], whole.inputs[2][:] = p["first"]
    for t in range(prof.steps):
        if t:
            whole.inputs[0][:], whole.inputs[1][:] = p["inputs"][t - 1]
        whole()
        assert np.array_equal(whole.outputs[0], tr["u"][t]), t
        whole.inputs[2][:] = whole.outputs[1]  # the memory carried
    fb, step = tr["step_time_feedback"], tr["step_time_c"]
    assert fb.shape == step.shape and np.all(fb > 0)
    plain = rti_functions(cfg.replace(rti=dataclasses.replace(cfg.rti, refresh=False, codegen=False)), False)
    def called(f: Any) -> set[str]:
        return {g.name() for g in f.find_functions()}

    prep = {"rti_stage", "rti_condensing_step"}
    assert called(plain.feedback) == {"rti_qp"} and prep <= called(plain.prepare)
    assert prep | {"rti_qp"} <= called(ctl.fns.feedback)



@needs_cc
def test_the_c_program_times_the_whole_step_without_changing_the_run(cfg, eta0):
    """``time_program``: the whole step timed in a C program without Python on the loop's inputs (memory carried
    from call to call): the same trajectory bit for bit, one time per step (how the times compare is
    ``benchmarks/controllers.py``'s to measure: on a loaded machine either can be the larger)."""
    prof = phase_drop(300, 100, 250, 0.8)
    plain = mpc_rti_rollout(cfg, prof, eta0, oracle=False, path="c")
    tr = mpc_rti_rollout(cfg, prof, eta0, oracle=False, path="c", time_program=True)
    assert "step_time_c_program" not in plain
    assert np.array_equal(plain["u"], tr["u"]) and np.array_equal(plain["eta"], tr["eta"])
    prog = tr["step_time_c_program"]
    assert prog.shape == (prof.steps,) and np.all(prog > 0)
    assert tr["step_time_feedback"].shape == (prof.steps,) and np.all(tr["step_time_feedback"] <= tr["step_time"])


def test_generated_c_has_no_machine_specific_flags():
    """Reported results come from generated C: no -march/-mtune/-mcpu, no FMA contraction (the same u on any
    machine of the architecture)."""
    assert not any(f.startswith(("-march", "-mtune", "-mcpu", "-mnative")) for f in codegen.CFLAGS)
    assert "-ffp-contract=off" in codegen.CFLAGS


def test_a_failed_qp_falls_back_to_the_base_controller(cfg, eta0):
    ctl = rti_functions(cfg.replace(rti=dataclasses.replace(cfg.rti, codegen=False)), False)
    d = _held(cfg, 3150.0)  # the sequence estimate of a balanced grid
    mem = ctl.init(eta0, d)
    u, _, ok = ctl.step(eta0, d, mem)
    assert float(ok[0]) == 1.0
    far = eta0.copy()
    far[2] = 1.01 * cfg.rti.trust_i * cfg.drive.i_max  # outside the trusted region
    u, mem_next, ok = ctl.step(far, d, mem)
    assert float(ok[0]) == 0.0 and np.all(np.asarray(u) == 0.0)
    # from the cold start it prepared, the next step with a measurement in range succeeds again
    _, _, ok = ctl.step(eta0, d, mem_next)
    assert float(ok[0]) == 1.0


@needs_cc
def test_a_qp_that_fails_in_generated_c_is_a_failure_not_the_last_output():
    """Generated code returns early on a failed QP, leaving its output buffers as the last call left them:
    the C path raises (the controller's fallback), it does not hand back the previous step's ``u``."""
    import casadi as ca

    from ocp.control.rti.controller import _Phase

    lo = ca.MX.sym("lo")
    qp = ca.conic("q", "daqp", {"h": ca.Sparsity.dense(1, 1), "a": ca.Sparsity.dense(1, 1)}, {"error_on_fail": False})
    f = ca.Function("qp_of_a_row", [lo], [qp(h=2.0, g=-1.0, a=1.0, lba=lo, uba=lo + 1.0, lbx=-1.0, ubx=1.0)["x"]])
    phase = _Phase(f, codegen.compile_function(f, ("daqp",)))
    assert phase(np.array([-0.5]))[0] == pytest.approx(0.5)
    with pytest.raises(RuntimeError, match="qp_of_a_row failed in generated C"):
        phase(np.array([2.0]))  # x >= 2 and x <= 1: infeasible


def test_the_fallback_holds_until_the_current_is_below_trust_release(cfg, eta0):
    """``rti.trust_release`` < ``trust_i``: after a fallback a current between the two keeps u = 0; without the
    hysteresis (the default, trust_release = trust_i) the same current is trusted."""
    d = _held(cfg, 3150.0)
    far, mid = eta0.copy(), eta0.copy()
    far[2] = 1.01 * cfg.rti.trust_i * cfg.drive.i_max
    mid[2] = 0.5 * (1.0 + cfg.rti.trust_i) * cfg.drive.i_max  # above trust_release = 1, below trust_i
    held = []
    for release in (cfg.rti.trust_i, 1.0):
        ctl = rti_functions(cfg.replace(rti=dataclasses.replace(cfg.rti, codegen=False, trust_release=release)), False)
        _, mem, ok = ctl.step(far, d, ctl.init(eta0, d))
        assert float(ok[0]) == 0.0
        u, _, ok = ctl.step(mid, d, mem)
        held.append(float(ok[0]) == 0.0 and np.all(np.asarray(u) == 0.0))
    assert held == [False, True]


@needs_cc
def test_first_fault_of_the_test_profile(cfg, eta0):
    """The acceptance figures of quality (not of time): v_dc >= 4930 V, |i_g| > i_max at most 14 ms."""
    from compare.run.scenarios import family

    sc = family(cfg, "test_first")[0]
    tr = mpc_rti_rollout(cfg, sc.profile, eta0, oracle=False)
    m = trajectory_metrics(tr, cfg)
    assert m["v_dc_min"] >= 4930.0
    assert m["time_above_i_max"] <= 0.014
    assert (~tr["solver_success"]).sum() <= 0.01 * tr["u"].shape[0]


def _clearance_runs(cfg, family_name: str, scenario: str, changes: dict[str, dict[str, Any]]) -> dict[str, tuple]:
    """``{name: (fallback steps, metrics)}`` of the causal RTI on one scenario under each change of ``cfg.rti``."""
    from compare.run.scenarios import family
    from ocp.model.steady_state import initial_state

    sc = [s for s in family(cfg, family_name) if s.name == scenario][0]
    eta0 = initial_state(cfg, sc.profile)
    runs = {}
    for name, change in changes.items():
        tr = mpc_rti_rollout(cfg.replace(rti=dataclasses.replace(cfg.rti, **change)), sc.profile, eta0, oracle=False)
        runs[name] = (int((~tr["solver_success"]).sum()), trajectory_metrics(tr, cfg))
    return runs


@needs_cc
def test_the_refresh_carries_a_two_phase_sag_through_its_clearance(cfg):
    """Two phases at 10 % for 300 ms, causal. With the shipped settings: no fallback, |i_g| at most 1.05 i_max,
    v_dc above 4 800 V (the base's minimum is 4 152 V). Without ``rti.refresh`` the QP prepared at the step
    before the clearance still predicts the faulted grid, the current collapses for three steps while the plan
    catches up and v_dc falls below 4 700 V."""
    runs = _clearance_runs(cfg, "two_phase", "two_phase_0.90", {"shipped": {}, "no refresh": {"refresh": False}})
    fallbacks, m = runs["shipped"]
    assert fallbacks == 0 and m["i_g_max"] <= 1.05 * cfg.drive.i_max and m["v_dc_min"] >= 4800.0
    assert runs["no refresh"][1]["v_dc_min"] < 4700.0


@needs_cc
def test_the_trust_region_carries_a_long_two_phase_sag_at_partial_load_through_its_clearance(cfg):
    """A two-phase sag to 30 % for 1.2 s at 40 % load (``robust_heldout_008``), causal. Shipped: no fallback,
    |i_g| at most 1.05 i_max. Without the trust region (``rti.trust_du = 1e3``) the one Gauss-Newton step of a
    linearisation made for the faulted grid leaves the region where it holds and the current trips the
    fallback."""
    runs = _clearance_runs(cfg, "robust", "robust_heldout_008", {"shipped": {}, "no trust region": {"trust_du": 1e3}})
    fallbacks, m = runs["shipped"]
    assert fallbacks == 0 and m["i_g_max"] <= 1.05 * cfg.drive.i_max
    assert runs["no trust region"][0] > 0


def test_without_a_compiler_the_python_path_runs(cfg, eta0, monkeypatch):
    monkeypatch.setattr(codegen, "compiler", lambda: None)
    c = cfg.replace(rti=dataclasses.replace(cfg.rti, u_weight=1.01 * cfg.rti.u_weight))  # not built before
    tr = mpc_rti_rollout(c, phase_drop(60, 10, 50, 1.0), eta0, oracle=False)
    assert not bool(tr["c_path"]) and "step_time_c" not in tr and tr["step_time"].shape == (60,)


def test_the_sparse_qp_of_hpipm_gives_the_condensed_solution(cfg, eta0):
    """One step from the same guess: the uncondensed QP (hpipm) and the condensed one (daqp) agree."""
    d = _held(cfg, 0.4 * cfg.drive.V_g)  # a deep symmetric sag: the QP has work to do
    us = []
    for solver in ("daqp", "hpipm"):
        ctl = rti_functions(cfg.replace(rti=dataclasses.replace(cfg.rti, qp_solver=solver, codegen=False)), False)
        u, _, ok = ctl.step(eta0, d, ctl.init(eta0, d))
        assert float(ok[0]) == 1.0
        us.append(np.asarray(u).ravel())
    assert np.abs(us[0]).max() > 1e-3
    assert np.abs(us[0] - us[1]).max() <= 1e-5 * max(1.0, np.abs(us[0]).max())


def test_the_healthy_grid_damping_acts_on_a_healthy_estimate_alone_and_alike_in_both_qps(cfg, eta0):
    """``rti.levenberg_healthy``: a step on a deep sag (faulted estimate) is the same whatever its value; the
    next step, on a healthy estimate, moves with it; the condensed QP (daqp) and the uncondensed one (hpipm)
    add it alike."""
    sag, healthy = _held(cfg, 0.4 * cfg.drive.V_g), _held(cfg, cfg.drive.V_g)
    u = {}
    for solver in ("daqp", "hpipm"):
        for weight in (cfg.rti.levenberg, 0.1):
            ctl = rti_functions(cfg.replace(rti=dataclasses.replace(cfg.rti, qp_solver=solver, codegen=False,
                                                                    levenberg_healthy=weight)), False)
            u1, mem, _ = ctl.step(eta0, sag, ctl.init(eta0, sag))
            u2, _, ok = ctl.step(eta0, healthy, mem)
            assert float(ok[0]) == 1.0
            u[solver, weight] = np.concatenate([np.asarray(u1).ravel(), np.asarray(u2).ravel()])
    for solver in ("daqp", "hpipm"):
        on_sag, on_healthy = np.abs(u[solver, 0.1] - u[solver, cfg.rti.levenberg]).reshape(2, 2).max(axis=1)
        assert on_sag == 0.0 and on_healthy > 1e-3
    for weight in (cfg.rti.levenberg, 0.1):
        assert np.abs(u["daqp", weight] - u["hpipm", weight]).max() <= 1e-5


@needs_cc
def test_the_damping_on_a_healthy_grid_keeps_a_partial_load_clearance_from_ringing(cfg):
    """Full phase-C loss at 50 % load for 300 ms, causal. After the clearance the one Gauss-Newton step per
    sample, undamped (``rti.levenberg_healthy = rti.levenberg``), swings u by up to 0.5 a step and the loop
    rings: |i_g| above 1.1 i_max and v_dc above the band. Damped on the healthy grid (shipped): no fallback,
    |i_g| at most 1.05 i_max and v_dc below the band's upper edge plus 0.5 %."""
    runs = _clearance_runs(cfg, "partial_load", "partial_load_0.50_1.00",
                           {"shipped": {}, "undamped": {"levenberg_healthy": cfg.rti.levenberg}})
    fallbacks, m = runs["shipped"]
    assert fallbacks == 0 and m["i_g_max"] <= 1.05 * cfg.drive.i_max
    assert m["v_dc_max"] <= (1.0 + cfg.drive.band + 0.005) * cfg.drive.v_ref
    assert runs["undamped"][1]["i_g_max"] > 1.1 * cfg.drive.i_max
    assert runs["undamped"][1]["v_dc_max"] > (1.0 + cfg.drive.band) * cfg.drive.v_ref


@needs_cc
@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="known limitation: on partial-load faults the RTI offset u drifts with the "
                   "current-PI integrators (u plus an integrator shift is a near-flat direction of the 10-step "
                   "objective); after the fault clears v_dc and |i_g| stay bounded, but u stays up to 1.4 for the "
                   "rest of the run, holding the wound-up integrators (README, 'Results')")
def test_partial_load_fault_stays_bounded_and_u_settles(cfg):
    """Full phase-C loss at 30 % load (steps 300-1500): v_dc in the band, |i_g| near i_max, u back near 0 after."""
    from compare.run.scenarios import family
    from ocp.model.steady_state import initial_state

    sc = [s for s in family(cfg, "partial_load") if s.name == "partial_load_0.30_1.00"][0]
    tr = mpc_rti_rollout(cfg, sc.profile, initial_state(cfg, sc.profile), oracle=False)
    i_g = np.hypot(tr["eta"][:, 2], tr["eta"][:, 3])
    assert tr["eta"][:, 1].max() <= cfg.drive.v_max
    assert i_g.max() <= 1.1 * cfg.drive.i_max
    assert np.abs(tr["u"][-300:]).max() <= 0.2  # steady state after the fault: u does not keep rotating


def test_the_terminal_cost_is_the_cost_to_go_of_the_linearised_cascade(cfg):
    """``rti.terminal_weight``: P = L'L solves A'PA - P + Q = 0 (A the dq closed loop per unit, Q the v_dc stage
    cost); the steady state it measures from follows the load (true steady states within 2e-3 per unit)."""
    from ocp.analysis.linearize import linearize_dq
    from ocp.control.rti.qp import terminal_cost
    from ocp.model.per_unit import state_scale
    from ocp.model.steady_state import operating_point

    L, z_eq, S = terminal_cost(cfg)
    sc = state_scale(cfg)
    a = linearize_dq(cfg).A * sc[None, :] / sc[:, None]
    q = np.zeros((10, 10))
    q[1, 1] = cfg.loss.alpha_nom * (sc[1] / cfg.drive.v_ref) ** 2
    P = L.T @ L
    assert np.abs(a.T @ P @ a - P + q).max() <= 1e-9 * np.abs(P).max()
    for load in (0.3, 0.5):
        z = operating_point(cfg, load) / sc
        assert np.abs(z_eq + S * (load - cfg.drive.load_fraction) * cfg.drive.tau_max - z).max() <= 2e-3


@needs_cc
def test_the_oracle_is_told_the_future_of_the_grid_it_acts_on(cfg):
    """A healthy grid 10 % above the model's V_g: the oracle predicts with the plant's own future (it tripped at
    step 37 when told the model's nominal grid) and stays at the operating point like the causal controller."""
    from ocp.model.scenarios import Profile
    from ocp.model.steady_state import initial_state

    plant = cfg.replace(drive=dataclasses.replace(cfg.drive, V_g=1.1 * cfg.drive.V_g))
    prof = Profile(300)
    out = mpc_rti_rollout(cfg, prof, initial_state(plant, prof), oracle=True, plant_cfg=plant)
    assert out["solver_success"].all()
    assert np.abs(out["eta"][:, 1] - cfg.drive.v_ref).max() < 1.0
