"""Real-time-iteration NMPC (``mpc-rti``): one Gauss-Newton SQP iteration per step, generated C.

Modules: :mod:`~ocp.control.rti.qp` (the per-unit model and the QP of one iteration, condensed or in
stage structure, and its terminal cost), :mod:`~ocp.control.rti.phases` (the feedback and preparation
phases as CasADi Functions and their generated C), :mod:`~ocp.control.rti.controller` (the split
controller of the closed-loop driver).

The same prediction model and loss as the Ipopt NMPC of :mod:`ocp.control.mpc`, solved
the way real-time NMPC is done in practice (Diehl's real-time iteration, as in
acados): per sampling period one SQP iteration of the multiple-shooting
problem, split into

- a **feedback phase**: when ``eta_t`` is measured, one QP whose data were
  prepared beforehand is solved with the new initial-state deviation, and
  ``u_t`` is applied;
- a **preparation phase**: the primal solution is shifted by one step
  (warm start), the closed loop is linearised along it and the QP of the next
  step is condensed, before the next measurement arrives.

Model: the closed loop :func:`ocp.model.closed_loop.step` (plant + PI cascade, the
exact ``fmin``/``fmax`` clamps) over the rPB offset ``u``, in the per-unit
states of :func:`ocp.model.per_unit.state_scale`, multiple shooting over ``rti.horizon``
steps: ``z_{k+1} = F(z_k, u_k, d_k)``. Loss: the loss of ``docs/model.md`` (:mod:`ocp.model.loss`)
in slack form (``alpha_nom (v-1)^2 + alpha_v s_v^2 + alpha_i s_i^2`` with
``1 - band <= v + s_v <= 1 + band``, ``s_v`` free, and ``|i_g| / i_max - s_i
<= rti.i_limit`` (below), ``s_i >= 0``; at the optimum ``s_v^2`` is the squared band violation,
below or above, as :mod:`ocp.optimal.nlp`'s two slacks give it, with one QP variable
fewer per step), plus ``rti.u_weight |u_k|^2``. Its Gauss-Newton Hessian is exact in
the outputs (the loss is quadratic in ``v`` and the slacks).

Optional terminal cost (``rti.terminal_weight``, default 0; :func:`~ocp.control.rti.qp.terminal_cost`): the v_dc
cost-to-go of the cascade alone from the last predicted state, from a discrete Lyapunov equation
on the linearised closed loop (measured on the hardest scenarios it made the iteration less robust
at every weight tried, ``docs/performance.md``).

Constraints, linearised along the guess: ``|m_b + u| / m_max - s_m <= rti.m_limit`` (the
saturation stays inactive, as in the closed-loop NLP; the margin absorbs the error of the
linearised norm), ``|u_j| <= rti.u_max``,
and the current limit as a constraint ``|i_g| / i_max - s_i <= rti.i_limit``
whose slack costs the loss's ``alpha_i s_i^2`` plus an exact L1 penalty
``rti.i_penalty s_i``: the limit holds whenever the QP can keep it, with a
margin (``i_limit`` < 1) for the error of the linearised norm and of the
prediction. The modulation's slack ``s_m`` costs ``alpha_i s_m^2 + 100 rti.i_penalty s_m``
(:func:`~ocp.control.rti.qp._slacks`): every row is soft, so a stale linearisation (a plan made for
the faulted grid, past the modulation limit after the clearance, which the trust region cannot bring
back in one step) leaves the QP feasible instead of failing it; with the row hard, 6 of the suite's 180
scenarios had fallback steps (503 in all), with it soft 2 (one step each; ``docs/performance.md``).

Trust region: each component of the step ``du`` (the change of ``u`` from the shifted plan) is bounded by
``rti.trust_du``. One Gauss-Newton iteration per step trusts a linearisation made for the last
prediction; when a fault clears, that prediction is wrong and the unbounded step of the QP jumped to the
``u_max`` box (``|u| = 10`` four steps after a sag to 20 % cleared), the current tripped the fallback and
v_dc left the band. With the step bounded the plan moves to the new grid over a few steps
(``docs/performance.md``, "The causal NMPC's prediction and robustness", has the suite's figures).

Refresh at a grid event (``rti.refresh``): the QP that the feedback solves was prepared one step
earlier on the prediction of that step, so at an onset or a clearance it predicts the grid before the
event. On the steps whose sequence estimate is of a new kind (the held vector at the event, the first
fit after it: ``d_in``'s last entry, set by the controller from the estimator) the feedback phase
prepares its QP again: the plan's ``u`` rolled out from the measured state on the new prediction (a
single-shooting guess, no defects), linearised and condensed there; a short-circuited branch, so the
other steps pay nothing and these pay one preparation more (test_first, C program: worst step 587 us
against a median of 153 us). On ``two_phase_0.90`` it lifts the causal v_dc min at the clearance from
4 675 V to 4 833 V at a lower current peak (``docs/performance.md``).

Damping on a healthy grid (``rti.levenberg_healthy``): where the sequence estimate shows a healthy grid
(the positive sequence within ``rpb.window_band`` of V_g and the negative one below ``rpb.window_neg``,
the tolerant window's normal operation) the feedback adds ``levenberg_healthy - levenberg`` to the
weight of ``|du|^2`` of the prepared QP: a Levenberg-Marquardt term that a fault's onset, where the
offset must act at once, does not pay. After the clearance of a long fault at partial load the cascade's
integrators are wound up and the one undamped Gauss-Newton step per sample swung ``u`` by up to the
trust region every step; the loop rang (``partial_load_0.50_1.00``: 2 548 A, v_dc up to 5 623 V). Damped,
it stays at 2 039 A and 5 083 V (``docs/performance.md``).

Condensing: the state deviations are eliminated,
``dz_k = Gamma_k du + Phi_k dz_0 + c_k`` (``c_k`` carries the shooting
defects), by one recursion step in SX mapped over the horizon (one loop in generated C, the sparsity
of the stage Jacobians kept; :func:`~ocp.control.rti.qp._condensing_step`), leaving a dense QP in
``[du (2 nb), s (3 nb)]`` with ``3N`` rows (``nb`` moves: one per step by default; with ``rti.moves`` below
the horizon the later moves are held over blocks of steps, each in the frame rotating with the grid,
:func:`~ocp.control.rti.qp.block_lengths`; measured, a 40-step prediction in 8-16 moves fails after a
fault's clearance, ``docs/performance.md``), solved
by ``rti.qp_solver`` (default ``daqp``, a dual active-set solver for dense QPs;
the others of :data:`ocp.model.params.RTI_QP_SOLVERS` work too, those of
:data:`~ocp.control.rti.qp.NO_CODEGEN` on the Python path only; on a 500-step phase loss, loaded
machine: daqp 114 us per step in C, osqp ~1 ms and 7 % failed QPs at its default
accuracy, qrqp ~20 ms, qpoases 0.4-0.6 ms on the Python path). ``rti.qp_solver =
"hpipm"`` instead solves the uncondensed multiple-shooting QP in its stage structure
(:class:`~ocp.control.rti.qp.Sparse`; in generated C too: CasADi's code generator leaves five of the
wheel's HPIPM options unset, which :func:`ocp.runtime.codegen._complete_hpipm_options` sets to the
plugin's defaults; around HPIPM the cold start is not
short-circuited, which crashes it); from the same guess it gives the condensed QP's step to 1e-5 (its
interior-point tolerance). The initial-state
deviation enters the gradient and the row bounds linearly, so the feedback
phase is one QP solve and a matrix-vector product.

Fallback: a QP whose solution is not finite or violates its own constraints
(beyond 1e-4, per unit) counts as failed; the step applies ``u = 0`` (the base
controller) and the next guess is the base controller's rollout (cold start).
The same fallback applies while the measured ``|i_g|`` exceeds ``rti.trust_i i_max``: far
outside the region where the linearisation of the last step holds, the PI cascade's current
loop takes over until the current is back (a guard against the divergence of a single
Gauss-Newton iteration per step on deep, unbalanced faults); with ``rti.trust_release`` below
``trust_i`` the fallback holds until the current is below ``trust_release i_max`` (hysteresis, held
in the last entry of ``mem``). ``solver_success`` records each
step (False: fallback).

Prediction of the disturbance: **causal** (``mpc-rti``) is given the sequence estimate of
:mod:`ocp.control.grid_predictor` (the fundamental's positive and negative sequence and those of the
harmonics of ``predictor.harmonics``, from the grid voltage measured up to ``t``; the load torque held)
and rotates each sequence by its order over the horizon inside the step; **oracle** (``mpc-rti-oracle``) is given the true ``d_{t..t+N}``.

The controller (:class:`~ocp.control.rti.controller.Rti`, an :class:`ocp.control.protocol.SplitController`) is three CasADi MX
``Function`` s of one graph: ``rti_feedback(eta[10], d_in, mem) -> (u[2], sol, ok)`` (the QP with the new
initial state: what lies between the measurement and ``u``), ``rti_prepare(eta, d_in, sol) -> mem_next``
(shift, or cold start on a fallback, then the next QP's data) and, for timing the two in a C program,
the whole step ``rti_step(eta, d_in, mem) -> (u, mem_next, ok)``; ``mem`` holds the guess and the prepared
QP. The **C path** (default when a C compiler is present, ``rti.codegen``) compiles them with
:mod:`ocp.runtime.codegen` and calls them through ``ctypes``; the **Python path** evaluates the same
``Function`` s in CasADi's virtual machine, to the same ``u``. The driver (:mod:`ocp.control.driver`) times
the feedback phase (``step_time_feedback``: the latency) and the whole step, and on request the whole
step in a generated C program without Python (``step_time_c_program``): the figure a real-time engineer
reads, which the claims judge.
"""

from ocp.runtime.exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
