"""The PI cascade as a controller: the paper's gains (the base) and the stronger classical baselines.

The cascade is part of the closed loop (:mod:`ocp.model.closed_loop`): its
gains are in the plant's ``controller`` section, and its offset ``u`` is 0.
A :class:`Cascade` with gains of its own (``cascade``) makes the driver
(:mod:`ocp.control.driver`) run the plant with them, from their operating
point at the profile's load: the drive's states are those of ``eta0`` (same
v_dc, speed and current), the integrators hold what these gains need there.

- ``base``: the paper's gains;
- ``pi-tuned``: the gains of :data:`TUNED` (``afe tune --optimize``);
- ``pi-ff``: the paper's gains with the load-power feedforward on (``K_ff = 1``, :mod:`ocp.model.pi_cascade`);
- ``pi-tuned-ff``: the gains of :data:`TUNED_FF` (``afe tune --optimize --feedforward``: gains and
  ``K_ff`` tuned together).

Its step evaluates the cascade's law (:func:`cascade_function`, generated C
where a compiler exists, else CasADi's virtual machine) on the measurement,
which is what the driver times: the computation a drive's controller does
each period.
"""

from __future__ import annotations

import tomllib
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ocp.model.backends import CASADI
from ocp.model.params import Config, ConfigError, ControllerParams, load_config
from ocp.model.pi_cascade import pi_cascade
from ocp.model.scenarios import Profile
from ocp.runtime import codegen

from .protocol import Program, Trajectory
from ocp.runtime.stored import ROOT

__all__ = ["TUNED", "TUNED_FF", "GAIN_SECTIONS", "gains_file", "cascade_function", "Cascade", "make_base",
           "make_pi_tuned", "make_pi_ff", "make_pi_tuned_ff"]

_CHECKPOINTS = ROOT / "rpb" / "checkpoints"
#: the shipped fault-tuned gains (``afe tune --optimize``), next to the rPB checkpoint
TUNED = _CHECKPOINTS / "pi-tuned.toml"
#: the shipped gains tuned with the feedforward (``afe tune --optimize --feedforward``)
TUNED_FF = _CHECKPOINTS / "pi-tuned-ff.toml"


#: the sections a gain file may hold: its gains, and the design targets ``afe tune --write`` puts beside them
GAIN_SECTIONS = ("controller", "tuning")


def gains_file(path: str | Path) -> ControllerParams:
    """The controller section of a TOML gain file (the other keys of the section at the preset's values).

    Raises ConfigError naming the file when it has no ``[controller]`` section (it would run the
    paper's gains under another name) or holds a section other than :data:`GAIN_SECTIONS`, e.g.
    ``[drive]``: a gain file sets the cascade's gains only; the drive is the run's (``--config``).
    """
    gains = load_config(path).controller  # refuses a missing, unreadable or invalid file, naming it
    sections = tomllib.loads(Path(path).read_text())
    if "controller" not in sections:
        raise ConfigError(f"gain file {path} has no [controller] section: it would run the paper's gains (a gain "
                          f"file holds them under [controller], as afe tune --optimize writes it)")
    other = [s for s in sections if s not in GAIN_SECTIONS]
    if other:
        raise ConfigError(f"gain file {path} has the section{'s' if len(other) > 1 else ''} "
                          f"{', '.join(f'[{s}]' for s in other)}, which a gain file does not set (only "
                          f"{', '.join(f'[{s}]' for s in GAIN_SECTIONS)}); the drive and the rest are the run's "
                          f"configuration (--config)")
    return gains


@lru_cache(maxsize=16)
def cascade_function(cfg: Config) -> ca.Function:
    """CasADi SX ``cascade(eta[10], d[3]) -> (tau_m, m_a, m_b, controller states at t+1 [6])``."""
    eta, d = ca.SX.sym("eta", 10), ca.SX.sym("d", 3)
    out = pi_cascade([eta[i] for i in range(10)], [0.0, 0.0], [d[0], d[1], d[2]], cfg.drive, cfg.controller,
                     CASADI)
    return ca.Function("cascade", [eta, d], [ca.vertcat(out.tau_m, out.m_a, out.m_b, out.xi_w, out.i_dc, out.xi_d,
                                                        out.xi_q, out.e_f, out.i_f)])


class Cascade:
    """The PI cascade alone (``u = 0``): :class:`ocp.control.protocol.Controller`.

    Parameters
    ----------
    cfg : the model configuration
    gains : the cascade's gains where they are not ``cfg.controller`` (None: the model's)
    """

    def __init__(self, cfg: Config, gains: ControllerParams | None = None):
        self.cascade = gains
        law = cascade_function(cfg if gains is None else cfg.replace(controller=gains))
        so = codegen.compile_function(law)
        self.in_c = so is not None
        self._f = law
        self._law = codegen.CFunction(law, so) if so is not None else law
        self._zero = np.zeros(2)

    def reset(self, eta0: np.ndarray, profile: Profile, plant: Config) -> None:
        """Nothing to reset: the cascade's states are part of ``eta``."""

    def step(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``u = 0``, after the cascade's law on the measurement (what the drive computes)."""
        if self.in_c:
            self._law.inputs[0][:], self._law.inputs[1][:] = eta, d
            self._law()
        else:
            self._law(eta, d)
        return self._zero

    def record(self) -> dict[str, np.ndarray]:
        """Nothing besides the trajectory."""
        return {}

    def program(self, traj: Trajectory) -> Program | None:
        """The run's calls of the law (on its measurements), for timing in a C program; None off the C path."""
        if not self.in_c:
            return None
        eta, d = traj["eta"], traj["d"]
        return Program(function=self._f, first=[eta[0], d[0]], inputs=[[eta[t], d[t]] for t in range(1, len(d))],
                       carry=[], libs=())


def make_base(cfg: Config, **_: Any) -> Cascade:
    """``base``: the paper's cascade, ``cfg``'s gains."""
    return Cascade(cfg)


def make_pi_tuned(cfg: Config, *, gains: str | Path | None = None, **_: Any) -> Cascade:
    """``pi-tuned``: the gains of ``gains`` (default :data:`TUNED`)."""
    return Cascade(cfg, gains_file(gains or TUNED))


def make_pi_ff(cfg: Config, **_: Any) -> Cascade:
    """``pi-ff``: ``cfg``'s gains with the load-power feedforward in full (``K_ff = 1``)."""
    return Cascade(cfg, replace(cfg.controller, K_ff=1.0))


def make_pi_tuned_ff(cfg: Config, *, gains: str | Path | None = None, **_: Any) -> Cascade:
    """``pi-tuned-ff``: the gains and feedforward of ``gains`` (default :data:`TUNED_FF`)."""
    return Cascade(cfg, gains_file(gains or TUNED_FF))
