"""The rPB controller in its IMC loop (paper Section 3), batched in torch for training.

Per step t, with the plant state ``eta_t`` and the internal model's
prediction ``hat_t`` (``hat_0 = eta_0``, the known initial state):

- ``p_hat_t = eta_t - hat_t`` where ``hat_t = F(eta_{t-1}, u_{t-1}, d_nom_{t-1})``
  is the benchmark closed loop driven by the *nominal* grid voltage. In
  nominal operation ``d = d_nom`` bit for bit, so ``p_hat`` is exactly 0.
- ``sigma_t`` (:func:`window`) from the measured grid voltage.
- ``M_2`` (the contracting REN, or with ``rpb.gamma > 0`` the REN with that
  l_2 gain bound; zero initial state) sees
  ``[p_hat_t / eta_base (10), sigma_t [v_dc/v_ref, i_g/i_max, v_g/V_g] (5)]``.
- ``M_inf`` (the bounded MLP) sees ``[v_g/V_g (2), v_dc/v_ref, i_g/i_max (2),
  tau_l/tau_max]``. Choice where the paper is vague: it lists
  ``[d, p_hat, v_dc, i_g]`` (16 numbers) but a first width of 6; we give the
  measured grid voltage ``v_g = v_g_nominal + delta v_g``, which carries the
  nominal disturbance and the fault that ``p_hat`` reconstructs, plus
  ``tau_l`` (the other component of d), ``v_dc`` and ``i_g``.
- ``u_t = M_2 * M_inf`` elementwise, the offset added to the base modulation
  before the saturation (the ``u`` input of :mod:`ocp.model.closed_loop`). With
  ``rpb.window = 'tolerant'`` (:class:`TolerantWindow`) ``u_t = sigma_t M_2 M_inf``:
  the paper gates only the REN's measured inputs, so any residual ``p_hat``
  that the internal model does not explain (a plant off the model, a healthy
  grid off nominal) reaches ``u`` through the REN while the window is shut;
  gated, the offset is exactly 0 there.

With ``rpb.inputs = 'dq'`` every vector input (``i_g``, ``v_g`` and the current
components of ``p_hat``) is expressed in the nominal grid's rotating frame (the
angle of ``v_g_nominal``, which the internal model already has) and ``u`` is
computed in that frame and rotated back: the controller then treats a fault
the same way at every angle of the grid period, and a fault on phase A as the
phase-C fault a third of a period later. Rotations keep norms, so the bounds
on ``M_2`` and ``M_inf`` and the zero offset in nominal operation are those of
the alpha-beta controller.

All controller inputs are per unit; ``eta_base`` (:func:`state_base`) is the
per-unit base of each state.
"""

from __future__ import annotations

import gc
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch._functorch.config
from torch import Tensor, nn

from ocp.model.backends import NUMPY, TORCH
from ocp.model.closed_loop import I_A, I_B, i_g_norm, simulate, torch_rows
from ocp.model.frames import rotate_by, rotation, sequences
from ocp.model.loss import stage_loss, stage_terms
from ocp.model.params import Config, ConfigError, ControllerParams, LossParams
from ocp.model.per_unit import E_F, state_scale
from ocp.model.pi_cascade import norm2
from ocp.model.scenarios import Profile, disturbance
from ocp.model.steady_state import initial_state

from .mlp import BoundedMLP, mlp_forward
from .ren import ContractingREN, L2GainREN, RenMatrices, ren_step

__all__ = ["N_REN_IN", "N_MLP_IN", "REN_MEASURED", "MLP_INPUTS", "state_base", "input_scale", "window", "make_window", "PaperWindow", "TolerantWindow", "sequence_estimate",
           "RpbModel", "Batch", "compares_to_base", "base_reference",
           "make_batch", "WEIGHTS", "loss_weights", "Step", "make_step", "captured", "n_terms",
           "Rollout", "rollout"]

N_REN_IN = 15
N_MLP_IN = 6


#: the measured signals the REN sees (times sigma), in order
REN_MEASURED = ("v_dc", "i_a", "i_b", "v_a", "v_b")
#: the inputs of the MLP, in order
MLP_INPUTS = ("v_a", "v_b", "v_dc", "i_a", "i_b", "tau_l")


def state_base(cfg: Config) -> np.ndarray:
    """(10,) per-unit base of the residual ``p_hat = eta - hat``: :func:`ocp.model.per_unit.state_scale`
    with ``e_f`` on ``v_ref``.

    The residual of ``e_f`` is exactly 0 at every step (its update reads ``v_dc`` and ``e_f``
    only, which the internal model takes from the plant), so its base does not change what rPB
    computes; it does change the rounding of the training gradients (relative 1e-6), and ``v_ref``
    is the base the shipped checkpoint was trained with.
    """
    base = state_scale(cfg)
    base[E_F] = cfg.drive.v_ref
    return base


def input_scale(cfg: Config, names: tuple[str, ...]) -> np.ndarray:
    """(len(names),) reciprocal per-unit bases of measured signals ``names`` (of :data:`REN_MEASURED`,
    :data:`MLP_INPUTS`): 1/v_ref (v_dc), 1/i_max (i_a, i_b), 1/V_g (v_a, v_b), 1/tau_max (tau_l)."""
    p = cfg.drive
    base = {"v_dc": p.v_ref, "i_a": p.i_max, "i_b": p.i_max, "v_a": p.V_g, "v_b": p.V_g, "tau_l": p.tau_max}
    return np.array([1 / base[k] for k in names])


def window(v_g: np.ndarray, cfg: Config) -> np.ndarray:
    """The rPB window ``sigma`` of a whole record, causal, per sample: :func:`make_window`'s filter run over it.

    Parameters
    ----------
    v_g : (..., T, 2) measured grid voltage alpha-beta, V

    Returns
    -------
    (..., T) float array of 0/1
    """
    v_g = np.asarray(v_g, dtype=float)
    f = make_window(cfg, v_g.shape[:-2])
    return np.stack([f.update(v_g[..., t, :]) for t in range(v_g.shape[-2])], axis=-1)


def make_window(cfg: Config, shape: tuple[int, ...] = ()) -> "PaperWindow | TolerantWindow":
    """The window filter of ``rpb.window``, for measurements of batch shape ``shape``: :class:`PaperWindow` or
    :class:`TolerantWindow`."""
    return TolerantWindow(cfg, shape) if cfg.rpb.window == "tolerant" else PaperWindow(cfg, shape)


class PaperWindow:
    """The paper's window (``docs/model.md``), one measurement at a time.

    ``sigma_t = 1`` where ``| |v_g,t| - V_g | > sigma_eps``; after that
    condition clears, ``sigma`` stays 1 until the next zero crossing of
    ``v_g_beta`` (a sign change between t-1 and t; sigma is 0 at that step)
    and at most ``rpb.hold_max`` steps. Any departure from the preset's ``V_g``
    opens it, a healthy grid a few per cent off nominal included.
    """

    def __init__(self, cfg: Config, shape: tuple[int, ...] = ()):
        self.cfg = cfg
        self._held = np.zeros(shape, dtype=int)  # steps since the condition was last true
        self._prev = np.zeros(shape, dtype=bool)
        self._neg: np.ndarray | None = None

    def update(self, v: np.ndarray) -> np.ndarray:
        """``sigma_t`` (shape,) 0/1 after the measurement ``v`` (shape + (2,)) V."""
        raw = np.abs(np.hypot(v[..., 0], v[..., 1]) - self.cfg.drive.V_g) > self.cfg.scenarios.sigma_eps
        neg = v[..., 1] < 0.0
        cross = (neg != self._neg) if self._neg is not None else np.zeros_like(self._prev)
        self._held = np.where(raw, 0, self._held + 1)
        self._prev = raw | (self._prev & ~cross & (self._held <= self.cfg.rpb.hold_max))
        self._neg = neg
        return self._prev.astype(float)


class TolerantWindow:
    """A window that tolerates normal grid operation, one measurement at a time.

    A step is faulted where the positive sequence of ``v_g`` leaves
    ``1 +- rpb.window_band``, where the negative sequence exceeds
    ``rpb.window_neg``, or where the positive sequence changed by more than
    ``rpb.window_jump`` since a quarter period before (all per unit of
    ``V_g``). ``sigma_t = 1`` from a faulted step to ``rpb.window_hold`` steps
    after the last one. A healthy grid some per cent off its nominal voltage
    or frequency, or with a few per cent of 5th and 7th harmonic, keeps it shut.

    The sequences are a delayed-signal cancellation over a quarter of the
    model's grid period (:func:`ocp.model.frames.sequences`); before a quarter
    period of measurements exists, the delayed sample is the present one
    rotated back by a quarter period (a balanced history: all of ``v_g``
    positive sequence). ``pos`` and ``neg`` hold the last magnitudes.
    """

    def __init__(self, cfg: Config, shape: tuple[int, ...] = ()):
        p = cfg.drive
        self.cfg = cfg
        self.q = max(1, int(round(p.steps_per_period / 4)))
        self._back = rotation(-p.w_grid * p.h * self.q)
        self._v: deque[np.ndarray] = deque(maxlen=self.q)  # the last q samples, oldest first
        self._pos: deque[np.ndarray] = deque(maxlen=self.q)
        self._since = np.full(shape, cfg.rpb.window_hold + 1)  # steps since the last faulted step
        self.pos = self.neg = np.zeros(shape)

    def update(self, v: np.ndarray) -> np.ndarray:
        """``sigma_t`` (shape,) 0/1 after the measurement ``v`` (shape + (2,)) V."""
        r, V_g = self.cfg.rpb, self.cfg.drive.V_g
        v = np.asarray(v, dtype=float)
        full = len(self._v) == self.q
        pos, neg = sequences(v, self._v[0] if full else v @ self._back.T)
        self.pos, self.neg = np.hypot(pos[..., 0], pos[..., 1]) / V_g, np.hypot(neg[..., 0], neg[..., 1]) / V_g
        jump = np.abs(self.pos - self._pos[0]) if full else np.zeros_like(self.pos)
        self._v.append(v)
        self._pos.append(self.pos)
        raw = (np.abs(self.pos - 1.0) > r.window_band) | (self.neg > r.window_neg) | (jump > r.window_jump)
        self._since = np.where(raw, 0, self._since + 1)
        return (self._since <= r.window_hold).astype(float)


def sequence_estimate(v_g: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The causal positive- and negative-sequence magnitudes of :class:`TolerantWindow` over a record ``v_g``
    (..., T, 2) V, per unit of ``V_g``: (pos, neg), each (..., T)."""
    v_g = np.asarray(v_g, dtype=float)
    f = TolerantWindow(cfg, v_g.shape[:-2])
    pos, neg = [], []
    for t in range(v_g.shape[-2]):
        f.update(v_g[..., t, :])
        pos.append(f.pos)
        neg.append(f.neg)
    return np.stack(pos, axis=-1), np.stack(neg, axis=-1)


class RpbModel(nn.Module):
    """``M_2`` (REN, 15 -> 2) and ``M_inf`` (bounded MLP, 6 -> hidden -> hidden -> 2).

    The REN is a :class:`~rpb.ren.ContractingREN` for ``rpb.gamma = 0`` (the default) and an
    :class:`~rpb.ren.L2GainREN` with the gain bound ``rpb.gamma`` otherwise. Initialised from
    ``torch.Generator().manual_seed(seed)``.
    """

    def __init__(self, cfg: Config, seed: int) -> None:
        super().__init__()
        r = cfg.rpb
        gen = torch.Generator().manual_seed(seed)
        self.ren: ContractingREN | L2GainREN
        if r.gamma > 0:
            self.ren = L2GainREN(N_REN_IN, 2, r.n_states, r.n_neurons, r.eps, r.init_std, gen, gamma=r.gamma)
        else:
            t = cfg.train
            slow = (t.ren_tau_min, t.ren_tau_max, t.ren_slow_std) if t.ren_init == "slow" else None
            self.ren = ContractingREN(N_REN_IN, 2, r.n_states, r.n_neurons, r.eps, r.init_std, gen, slow=slow)
        self.mlp = BoundedMLP((N_MLP_IN, r.mlp_hidden, r.mlp_hidden, 2), r.init_std, gen)


@dataclass(frozen=True)
class Batch:
    """Disturbances of a batch, time- and feature-major: ``d``, ``d_nom`` (T, 3, B), ``sigma`` (T, 1, B),
    ``eta0`` (10, B)."""

    d: Tensor
    d_nom: Tensor
    sigma: Tensor
    eta0: Tensor
    reference: Tensor | None = None

    def to(self, dtype: torch.dtype, device: torch.device | str | None = None) -> "Batch":
        """The batch in ``dtype`` (on ``device``, default where it is)."""
        def move(a: Tensor) -> Tensor:
            return a.to(dtype=dtype, device=device)

        ref = None if self.reference is None else move(self.reference)
        return Batch(move(self.d), move(self.d_nom), move(self.sigma), move(self.eta0), ref)

    def select(self, idx: Tensor | slice) -> "Batch":
        """The samples ``idx`` (the last axis)."""
        ref = None if self.reference is None else self.reference[..., idx]
        return Batch(self.d[..., idx], self.d_nom[..., idx], self.sigma[..., idx], self.eta0[..., idx], ref)


def compares_to_base(cfg: Config) -> bool:
    """Whether training compares rPB with its cascade alone (``train.worse_weight`` or ``train.never_weight``)."""
    return cfg.train.worse_weight > 0 or cfg.train.never_weight > 0


def base_reference(cfg: Config, profiles: list[Profile], eta0: np.ndarray) -> np.ndarray:
    """(T, 3, B) what the cascade alone (u = 0) does on each profile: rows ``l_t`` (its stage loss at
    steps 1..T), its lowest ``v_dc`` (V) and its highest ``|i_g|`` (A) over the profile (the same at every t).
    With ``train.never_against = 'own+paper'`` and a cascade other than the paper's, the extremes are the
    stricter of the two cascades' (the higher lowest v_dc, the lower highest |i_g|): the plug-in is held
    to be never worse than either.

    ``eta0`` (10, B): each sample's initial state. The reference of ``train.worse_weight`` and
    ``train.never_weight``.
    """
    paper = cfg.replace(controller=ControllerParams())
    also_paper = cfg.train.never_against == "own+paper" and paper.controller != cfg.controller
    out = []
    for k, pr in enumerate(profiles):
        eta = simulate(cfg, eta0[:, k], disturbance(pr, cfg.drive), with_signals=False)["eta"][1:]
        i_norm = i_g_norm(eta)
        v_low, i_high = eta[:, 1].min(), i_norm.max()
        if also_paper:
            other = simulate(paper, initial_state(paper, pr), disturbance(pr, cfg.drive), with_signals=False)["eta"]
            v_low = max(v_low, other[1:, 1].min())
            i_high = min(i_high, i_g_norm(other[1:]).max())
        ones = np.ones_like(i_norm)
        out.append(np.stack([stage_loss(eta[:, 1], i_norm, cfg, NUMPY), v_low * ones, i_high * ones], axis=1))
    return np.stack(out, axis=2)


def make_batch(cfg: Config, profiles: list[Profile], eta0: np.ndarray | None = None) -> Batch:
    """Stack the profiles (same horizon) of a batch. float64.

    Every sample starts at ``eta0`` (10,), or, by default, in the steady state of its own load
    (:func:`ocp.model.steady_state.initial_state`). When training compares with the cascade alone
    (:func:`compares_to_base`) the batch carries what it does (:func:`base_reference`).
    """
    p = cfg.drive
    d = np.stack([disturbance(pr, p) for pr in profiles], axis=2)
    d_nom = np.stack([disturbance(pr, p, nominal=True) for pr in profiles], axis=2)
    sigma = window(np.transpose(d[:, 1:], (2, 0, 1)), cfg).T[:, None, :]
    if eta0 is None:
        eta = np.stack([initial_state(cfg, pr) for pr in profiles], axis=1)
    else:
        eta = np.repeat(np.asarray(eta0, dtype=float).reshape(10, 1), len(profiles), axis=1)
    arrays = [d, d_nom, sigma, eta]
    if compares_to_base(cfg):
        arrays.append(base_reference(cfg, profiles, eta))
    return Batch(*(torch.from_numpy(np.ascontiguousarray(a)) for a in arrays))


StepFn = Callable[..., tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]

#: the loss weights a step takes as an input tensor, in order (``loss`` and ``train`` sections)
WEIGHTS = ("alpha_nom", "alpha_v", "alpha_i", "worse_weight", "never_weight")


def loss_weights(cfg: Config, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> Tensor:
    """(5,) the weights of :data:`WEIGHTS` from ``cfg``: an input of the step, not a constant of its graph."""
    w, t = cfg.loss, cfg.train
    return torch.tensor([w.alpha_nom, w.alpha_v, w.alpha_i, t.worse_weight, t.never_weight], dtype=dtype,
                        device=device)


@dataclass(frozen=True)
class Step:
    """A (compiled) IMC step and the loss weights it is called with.

    ``step(eta, hat, x, d, dn, sig, ren_mats, mlp_layers[, ref])`` calls ``fn`` with ``weights``
    (:func:`loss_weights`) after ``mlp_layers``. The weights are an input of the compiled graph, so
    :meth:`reweighted` gives the same step for other loss weights without compiling again (a sweep
    over barrier weights compiles once).
    """

    fn: StepFn
    weights: Tensor
    compares: bool

    def __call__(self, *args: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        return self.fn(*args[:8], self.weights, *args[8:])

    def reweighted(self, cfg: Config) -> "Step":
        """This step with the loss weights of ``cfg`` (the rest of ``cfg`` must be the step's)."""
        if compares_to_base(cfg) != self.compares:
            raise ConfigError("train.worse_weight and train.never_weight decide whether the step compares with "
                              "the cascade alone: a step built with them "
                              f"{'nonzero' if self.compares else 'both 0'} cannot take weights with them "
                              f"{'both 0' if self.compares else 'nonzero'}; build another with make_step")
        return Step(self.fn, loss_weights(cfg, self.weights.dtype, self.weights.device), self.compares)


def make_step(cfg: Config, compile: bool = False, dtype: torch.dtype = torch.float64, unroll: int = 1,
              device: torch.device | str | None = None, graphs: bool = False) -> Step:
    """``unroll`` batched IMC steps for ``cfg``, feature-major (every tensor is ``(features, batch)``).

    ``step(eta, hat, x, d, dn, sig, ren_mats, mlp_layers[, ref]) ->
    (eta_next, hat_next, x_next, u (unroll, 2, B; detached), loss_terms (n_terms(cfg),) summed over the batch
    and the steps)`` with ``d``, ``dn`` (unroll, 3, B) and ``sig`` (unroll, 1, B) the disturbances of those
    steps; when training compares with the cascade alone (:func:`compares_to_base`) also ``ref``
    (unroll, 3, B) of :func:`base_reference` and a fourth term, the sum of ``worse_weight * relu(l_t - l_t^base)``
    and the never-worse barrier ``never_weight * (relu((v_low - v_dc) / v_ref)^2 + relu((|i_g| - i_high) / i_max)^2)``
    with ``v_low``, ``i_high`` the cascade's extremes on that profile. The loss weights
    (:data:`WEIGHTS`) are an input of the step (:class:`Step`), not constants of its graph.

    With ``compile`` the whole step, the equilibrium layer's forward and
    backward recursions included, is ``torch.compile``-d into fused kernels
    (the per-op overhead of ~200 tiny ops per step dominates otherwise);
    ``unroll`` steps per call share one call's overhead.
    Feature-major rows are contiguous, so the fused loops vectorise over the
    batch. Same equations either way. ``device``: where the step's constants
    live (default the CPU). With ``graphs`` the step is captured as a CUDA
    graph (:func:`captured`) where ``device`` is a CUDA device, and runs eager
    elsewhere; it replaces ``compile``.
    """
    device = torch.device("cpu" if device is None else device)
    col = {"dtype": dtype, "device": device}
    base = torch.tensor(state_base(cfg), **col)[:, None]
    s_scale = torch.tensor(input_scale(cfg, REN_MEASURED), **col)[:, None]
    m_scale = torch.tensor(input_scale(cfg, MLP_INPUTS), **col)[:, None]
    dq, V_g, gate = cfg.rpb.inputs == "dq", cfg.drive.V_g, cfg.rpb.window == "tolerant"
    v_ref, i_max = cfg.drive.v_ref, cfg.drive.i_max
    # the terms unweighted (every weight 1: the same products as the weighted ones), weighted by the input
    unit = cfg.replace(loss=LossParams(alpha_nom=1.0, alpha_v=1.0, alpha_i=1.0))

    def one(eta: Tensor, hat: Tensor, x: Tensor, d_t: Tensor, dn_t: Tensor, sig_t: Tensor,
            ren_mats: tuple[Tensor, ...], mlp_layers: tuple[tuple[Tensor, Tensor], ...], weights: Tensor,
            ref_t: Tensor | None = None):
        if dq:
            # cos and sin of the nominal grid's angle (|v_g_nominal| = V_g); the order of REN_MEASURED
            # and MLP_INPUTS with each alpha-beta pair in that frame
            c, s = dn_t[1:2] / V_g, dn_t[2:3] / V_g

            def to_dq(v: Tensor) -> Tensor:
                return torch.cat(rotate_by(v[0:1], v[1:2], c, -s), dim=0)

            i_dq, v_dq, ph = to_dq(eta[2:4]), to_dq(d_t[1:3]), eta - hat
            p_hat = torch.cat([ph[0:2], to_dq(ph[2:4]), ph[4:]], dim=0)
            ren_in = torch.cat([p_hat / base, sig_t * torch.cat([eta[1:2], i_dq, v_dq], dim=0) * s_scale], dim=0)
            mlp_in = torch.cat([v_dq, eta[1:2], i_dq, d_t[:1]], dim=0) * m_scale
        else:
            meas = torch.cat([eta[1:4], d_t[1:3]], dim=0)  # v_dc, i_a, i_b, v_a, v_b
            ren_in = torch.cat([(eta - hat) / base, sig_t * meas * s_scale], dim=0)
            mlp_in = torch.cat([d_t[1:3], eta[1:4], d_t[:1]], dim=0) * m_scale
        x_next, y = ren_step(RenMatrices(*ren_mats), x, ren_in)
        u = y * mlp_forward(list(mlp_layers), mlp_in)
        if gate:
            u = u * sig_t  # rpb.window = 'tolerant': exactly 0 while the window is shut
        if dq:
            u = torch.cat(rotate_by(u[0:1], u[1:2], c, s), dim=0)
        # plant and internal model in one batched call on rows of 2B: same state and u, real vs nominal
        # grid; feature-major throughout, so the rows stay contiguous and nothing is transposed
        rows = torch_rows(torch.cat([eta, eta], 1).unbind(0), torch.cat([u, u], 1).unbind(0),
                          torch.cat([d_t, dn_t], 1).unbind(0), cfg)
        eta_next, hat_next = torch.stack(rows).chunk(2, dim=1)
        i_norm = norm2(TORCH, eta_next[I_A], eta_next[I_B])
        nom, bv, bi = stage_terms(eta_next[1], i_norm, unit, TORCH)
        terms = (weights[0] * nom, weights[1] * bv, weights[2] * bi)
        if ref_t is not None:
            below = torch.relu((ref_t[1] - eta_next[1]) / v_ref)
            above = torch.relu((i_norm - ref_t[2]) / i_max)
            terms = (*terms, weights[3] * torch.relu(terms[0] + terms[1] + terms[2] - ref_t[0])
                     + weights[4] * (below * below + above * above))
        return eta_next, hat_next, x_next, u, torch.stack([t.sum() for t in terms])

    def step(eta: Tensor, hat: Tensor, x: Tensor, d: Tensor, dn: Tensor, sig: Tensor,
             ren_mats: tuple[Tensor, ...], mlp_layers: tuple[tuple[Tensor, Tensor], ...], weights: Tensor):
        us, total = [], 0.0
        for k in range(unroll):
            eta, hat, x, u, terms = one(eta, hat, x, d[k], dn[k], sig[k], ren_mats, mlp_layers, weights)
            us.append(u)
            total = total + terms
        # u is returned to be looked at, not differentiated: detached, the backward gets no zero gradient
        # for it to materialise and add
        return eta, hat, x, torch.stack(us).detach(), total

    def step_worse(eta: Tensor, hat: Tensor, x: Tensor, d: Tensor, dn: Tensor, sig: Tensor,
                   ren_mats: tuple[Tensor, ...], mlp_layers: tuple[tuple[Tensor, Tensor], ...], weights: Tensor,
                   ref: Tensor):
        us, total = [], 0.0
        for k in range(unroll):
            eta, hat, x, u, terms = one(eta, hat, x, d[k], dn[k], sig[k], ren_mats, mlp_layers, weights, ref[k])
            us.append(u)
            total = total + terms
        return eta, hat, x, torch.stack(us).detach(), total

    compares = compares_to_base(cfg)
    chosen = step_worse if compares else step
    if graphs:
        fn = captured(chosen, device)
    else:
        fn = _compiled(chosen) if compile else chosen
    return Step(fn, loss_weights(cfg, dtype, device), compares)


def captured(step: StepFn, device: torch.device) -> StepFn:
    """``step`` captured as a CUDA graph on a CUDA ``device``: ``torch.compile`` with ``mode =
    'reduce-overhead'`` (fused kernels, replayed from CUDA graphs, so that the launch cost of each call
    is paid once at capture); ``step`` itself, eager, on any other device (what a CPU test of the device
    path runs).

    The caller marks the start of each rollout with :func:`torch.compiler.cudagraph_mark_step_begin`
    (:func:`rollout` does), so that a replay may reuse the buffers of the previous rollout's graphs.
    """
    if device.type != "cuda":
        return step
    return torch.compile(step, mode="reduce-overhead", dynamic=False, fullgraph=True)


def n_terms(cfg: Config) -> int:
    """Loss terms of a training rollout: nominal, v_dc barrier, |i_g| barrier (and ``worse`` when training
    compares with the cascade alone, :func:`compares_to_base`)."""
    return 4 if compares_to_base(cfg) else 3


def _compiled(step: StepFn) -> StepFn:
    """``torch.compile`` of ``step``, its graphs partitioned with views recomputed in the backward.

    The equilibrium recursions read every coefficient ``D11[i, j]`` as a
    scalar view; by default the partitioner saves those views as q(q-1)/2
    separate 0-d activations per call (231 for the default REN), whose
    per-tensor bookkeeping cost more than all the equilibrium arithmetic.
    Recomputed, the backward reads ``D11`` itself. The setting is read when a
    graph is (re)compiled, i.e. inside a call. The generated code skips its
    size and stride asserts on ~140 tensors per call (dynamo's guards already
    check the inputs; the backward's come from the forward graph). Its
    wrapper, which allocates the buffers, makes the hundreds of views of
    them and calls the kernels, is C++ rather than Python: ~15% less time
    per step, for a longer compile (the first epoch of a training run: ~3.5 min
    with a cold inductor cache instead of ~1 min).
    """
    options = {"size_asserts": False, "cpp_wrapper": True}
    compiled = torch.compile(step, dynamic=False, fullgraph=True, options=options)
    recompute_views = torch._functorch.config.patch(recompute_views=True)

    def call(*args: object) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        with recompute_views:
            return compiled(*args)

    return call


@dataclass(frozen=True)
class Rollout:
    """Result of :func:`rollout`: ``loss_terms`` (:func:`n_terms`,) means over steps 1..T and samples
    (nominal, v_dc barrier, |i_g| barrier[, worse than base]); ``eta`` (T+1, B, 10) and ``u`` (T, B, 2)
    when kept."""

    loss_terms: Tensor
    eta: Tensor | None = None
    u: Tensor | None = None

    @property
    def loss(self) -> Tensor:
        return self.loss_terms.sum()


def rollout(model: RpbModel, batch: Batch, step: Step, unroll: int = 1, keep: bool = False,
            n_total: int | None = None) -> Rollout:
    """Simulate the closed loop with rPB over the batch (BPTT-ready when grad is enabled).

    ``step`` comes from :func:`make_step` with the same ``unroll``, which must
    divide the horizon, and holds the loss weights. The REN's derived matrices are built once here, not
    per step. Python's cyclic garbage collector is paused meanwhile: its
    passes over the growing autograd graph doubled the forward time, and the
    graph holds no cycles for it to free. ``n_total`` (default B) is the number
    of samples the mean is over: the whole mini-batch when this batch is one
    process's slice of it (:mod:`rpb.distributed`), so that the processes'
    losses and gradients add up to the mini-batch's.
    """
    T, _, B = batch.d.shape
    if T % unroll:
        raise ValueError(f"the horizon {T} is not a multiple of unroll = {unroll}")
    mats = model.ren.matrices().as_tuple()
    layers = tuple(model.mlp.params())
    eta = hat = batch.eta0
    x = eta.new_zeros(model.ren.n_states, B)
    if torch.is_grad_enabled():
        # inputs that require grad from the first call on: a compiled step then sees one
        # kind of input at every call and compiles one graph, not two (the extra grads are tiny)
        eta, hat, x = (v.clone().requires_grad_() for v in (eta, hat, x))
    total = eta.new_zeros(3 if batch.reference is None else 4)
    extra = () if batch.reference is None else (batch.reference,)
    etas, us = [eta], []
    if step.weights.device.type == "cuda":
        torch.compiler.cudagraph_mark_step_begin()  # a new rollout: the graphs' buffers of the last may be reused
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for t in range(0, T, unroll):
            sl = slice(t, t + unroll)
            eta, hat, x, u, terms = step(eta, hat, x, batch.d[sl], batch.d_nom[sl], batch.sigma[sl], mats, layers,
                                         *(e[sl] for e in extra))
            total = total + terms
            if keep:
                etas.append(eta)
                us.append(u)
    finally:
        if gc_was_enabled:
            gc.enable()
    res = total / (T * (B if n_total is None else n_total))
    if keep:
        if unroll != 1:
            raise ValueError("keep=True needs unroll = 1 (the intermediate states of a call are not returned)")
        return Rollout(res, torch.stack(etas).transpose(1, 2), torch.cat(us).transpose(1, 2))
    return Rollout(res)
