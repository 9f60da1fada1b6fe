"""The registry of controllers: one record per controller that ``afe simulate`` and ``afe compare`` run.

Adding a controller is one class and one :func:`register` call below: the
class (an :class:`ocp.control.protocol.Controller`, in the module that owns
it) and a factory ``make(cfg, **options) -> Controller`` named by the
record's ``make``. Every closed-loop controller runs through the one driver
(:func:`ocp.control.driver.run`), which owns the plant, the disturbance, the
signals, the envelope and the timing; :func:`runner` gives the callable the
suite and the command line use,
``run(cfg, profile, eta0, *, plant_cfg=None, eta0_scale=None, time_program=False, **options)``
-> the driver's :class:`~ocp.control.protocol.Trajectory`. ``cfg`` is the
model the controller knows; ``plant_cfg`` (default ``cfg``) is the drive it
acts on, for model-mismatch studies; ``eta0_scale`` (10,) scales the
operating point of a controller that starts from one of its own
(``benchmarks/perturbation.py``); ``time_program`` times the whole step of a
controller compiled to C in a C program (the suite asks for it on the
scenario whose timing the claims judge). Factories are imported only when
used.

The suite, the run key, the command line, the report's tables and figures
all read the records; nothing else names a controller: the claims and the
"never worse" table pick controllers by their roles (:attr:`Controller.kind`,
``causal``, ``paper``, ``realtime``, ``plugs_into``) through :func:`select`
and :func:`one`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ocp.control import driver
from ocp.control.protocol import Controller as ControllerObject, Trajectory
from ocp.model.closed_loop import simulate
from ocp.model.params import Config
from ocp.model.scenarios import Profile, disturbance
from ocp.runtime import stored

__all__ = ["Controller", "KINDS", "REGISTRY", "ROOT", "register", "get", "select", "one", "realtime_nmpc", "runner", "reference",
           "bound", "closed_loop", "availability", "run_base"]

#: the folder that holds the packages (``ocp``, ``rpb``, ``compare``, ``afe``), against which ``depends`` and
#: ``needs`` are resolved: the repository root in a checkout or an editable install, ``site-packages`` in an
#: installed wheel (which holds every file a controller needs: ``pyproject.toml``'s package data); the one
#: root of :mod:`ocp.runtime.stored`, against which the run key hashes the ``depends``
ROOT = stored.ROOT
#: what a controller is, by ``kind``
KINDS = {
    "reference": "the PI cascade alone (u = 0): the base every other controller is compared with",
    "cascade": "a classical variant of the PI cascade (other gains, feedforward)",
    "plug-in": "a learned offset added to a cascade (rPB)",
    "nmpc": "a nonlinear model-predictive controller",
    "bound": "the offline OCP bound: not a closed-loop controller",
}


@dataclass(frozen=True)
class Controller:
    """One controller of the suite.

    Attributes
    ----------
    name : the name on the command line and in the report, e.g. ``"mpc-rti"``
    make : ``"module:function"`` of its factory ``make(cfg, **options) -> Controller`` (see the module
        docstring); for the ``bound`` kind, the module that computes the bounds of a list of profiles
    label : what the legends and tables call it
    style : matplotlib keyword arguments of its lines, as ``((key, value), ...)``
    costly : True: it runs only on ``afe compare --costly-scenarios``
    options : factory keywords the command line may set (``--option NAME.KEY=VALUE``)
    depends : paths (files or folders, relative to :data:`ROOT`) its results depend on;
        their contents enter the run key of ``afe compare``
    needs : files inside a package (``"package/path"``, relative to :data:`ROOT`) that must exist for
        it to run, e.g. a shipped checkpoint; an option given on the command line whose value is a
        file replaces them
    kind : one of :data:`KINDS`; exactly one controller is the ``"reference"`` and one the ``"bound"``
    plugs_into : for a plug-in added to a cascade other than the reference's, the registered
        controller that is that cascade alone (the "never worse" table compares with both)
    causal : False for an oracle: it knows the disturbance ahead of time
    paper : True for the paper's own designs (its PI cascade and its rPB): the paper's claims are
        about the plug-in with ``paper=True``
    realtime : True when it is built to compute each step within the sampling period h (the claims
        judge the causal real-time NMPC's per-step time against h)
    """

    name: str
    make: str
    label: str
    style: tuple[tuple[str, Any], ...] = ()
    costly: bool = False
    options: tuple[str, ...] = ()
    depends: tuple[str, ...] = ("ocp",)
    needs: tuple[str, ...] = ()
    kind: str = ""
    plugs_into: str = ""
    causal: bool = True
    paper: bool = False
    realtime: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"controller {self.name!r}: kind = {self.kind!r} is invalid; valid: {', '.join(KINDS)}")
        if ":" not in self.make and self.kind != "bound":
            raise ValueError(f"controller {self.name!r}: make = {self.make!r} must read 'module:function'")
        for rel in self.needs:  # outside a package, an installed wheel would not hold it
            if not (ROOT / rel.partition("/")[0] / "__init__.py").is_file():
                raise ValueError(f"controller {self.name!r}: needs = {rel!r} must name a file inside a package, "
                                 f"e.g. 'rpb/checkpoints/paper.safetensors'")

    @property
    def plot_style(self) -> dict[str, Any]:
        """``style`` as keyword arguments, with ``label``."""
        return {"label": self.label, **dict(self.style)}


#: every registered controller by name, in registration order (the order of tables and legends)
REGISTRY: dict[str, Controller] = {}


def register(controller: Controller) -> Controller:
    """Add ``controller`` to :data:`REGISTRY`; a name may be registered once."""
    if controller.name in REGISTRY:
        raise ValueError(f"controller {controller.name!r} is registered already")
    REGISTRY[controller.name] = controller
    return controller


def get(name: str) -> Controller:
    """The record of ``name``; a ValueError naming the valid ones otherwise."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; valid: {', '.join(REGISTRY)}") from None


def _import(path: str) -> Callable[..., ControllerObject]:
    module, _, func = path.partition(":")
    return getattr(importlib.import_module(module), func)


def runner(name_or_path: str) -> Callable[..., Trajectory]:
    """What runs a registered controller, or the factory at a ``"module:function"`` path (what worker processes
    get), in closed loop through :func:`ocp.control.driver.run`; its options go to the factory."""
    make = _import(name_or_path if ":" in name_or_path else get(name_or_path).make)

    def run(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
            eta0_scale: np.ndarray | None = None, time_program: bool = False, **options: Any) -> Trajectory:
        return driver.run(make(cfg, **options), cfg, profile, eta0, plant_cfg=plant_cfg, eta0_scale=eta0_scale,
                          time_program=time_program)

    return run


_FIELDS = ("kind", "plugs_into", "causal", "paper", "realtime", "costly")


def select(**attrs: Any) -> list[Controller]:
    """The registered controllers whose attributes equal ``attrs`` (e.g. ``kind="plug-in"``), in registry order."""
    bad = [k for k in attrs if k not in _FIELDS]
    if bad:
        raise ValueError(f"cannot select controllers by {bad[0]!r}; valid: {', '.join(_FIELDS)}")
    return [c for c in REGISTRY.values() if all(getattr(c, k) == v for k, v in attrs.items())]


def _described(attrs: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in attrs.items())


def one(**attrs: Any) -> Controller | None:
    """The one registered controller with ``attrs`` (see :func:`select`); None where there is none, a ValueError
    where there are several."""
    found = select(**attrs)
    if len(found) > 1:
        raise ValueError(f"the registry must hold at most one controller with {_described(attrs)}, it holds "
                         f"{[c.name for c in found]}")
    return found[0] if found else None


def _exactly_one(kind: str) -> Controller:
    found = select(kind=kind)
    if len(found) != 1:
        raise ValueError(f"the registry must hold exactly one {kind!r} controller, it holds "
                         f"{[c.name for c in found]}")
    return found[0]


def run_base(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None
             ) -> dict[str, np.ndarray]:
    """The reference's trajectory (the PI cascade alone, ``u = 0``, by the definition of its kind) on the plant
    ``plant_cfg`` (default ``cfg``), without a controller to time: :func:`ocp.model.closed_loop.simulate`, bit
    for bit the driver's run of the reference (``tests/test_driver.py``). What residuals are taken against."""
    plant = plant_cfg or cfg
    return simulate(plant, eta0, disturbance(profile, plant.drive))


def realtime_nmpc() -> str | None:
    """The causal real-time NMPC whose computation time the claims judge (None without one)."""
    c = one(kind="nmpc", causal=True, realtime=True)
    return c.name if c else None


def reference() -> Controller:
    """The base controller: every other controller's residuals and differences are taken against it."""
    return _exactly_one("reference")


def bound() -> Controller:
    """The offline OCP bound."""
    return _exactly_one("bound")


def closed_loop() -> list[str]:
    """Names of the closed-loop controllers (what ``afe simulate`` can run)."""
    return [c.name for c in REGISTRY.values() if c.kind != "bound"]


def availability(options: dict[str, dict[str, Any]] | None = None) -> dict[str, str]:
    """``"ok"`` for every registered controller that can run now, otherwise why not.

    A controller is unavailable when its factory's module does not import or a file it needs is
    missing; a file given in ``options[name]`` replaces the controller's ``needs``.
    """
    status = {}
    for c in REGISTRY.values():
        given = [Path(v) for v in (options or {}).get(c.name, {}).values() if isinstance(v, (str, Path))]
        needed = [p for p in given if p.suffix] or [ROOT / n for n in c.needs]
        try:
            module = c.make.partition(":")[0]
            importlib.import_module(module)
            missing = [p for p in needed if not p.is_file()]
            if missing:
                raise FileNotFoundError(f"{missing[0]} is missing")
            status[c.name] = "ok"
        except (ImportError, FileNotFoundError) as exc:
            status[c.name] = f"not available ({exc})"
    return status


register(Controller("base", "ocp.control.cascades:make_base", "base (PI cascade)", (("color", "tab:blue"),),
                    kind="reference", paper=True, realtime=True))
register(Controller("rpb", "rpb.export:make_rpb", "rPB", (("color", "tab:orange"),), options=("checkpoint",),
                    depends=("ocp", "rpb"), needs=("rpb/checkpoints/paper.safetensors",), kind="plug-in",
                    paper=True, realtime=True))
# the robust rPB is trained on, and runs on, the fault-tuned cascade with feedforward (its checkpoint's gains)
register(Controller("rpb-robust", "rpb.export:make_rpb_robust", "rPB robust (on pi-tuned-ff)",
                    (("color", "tab:orange"), ("ls", ":")), options=("checkpoint",), depends=("ocp", "rpb"),
                    needs=("rpb/checkpoints/robust.safetensors",), kind="plug-in", plugs_into="pi-tuned-ff",
                    realtime=True))
register(Controller("mpc", "ocp.control.mpc:make_mpc", "NMPC (Ipopt, causal)", (("color", "tab:green"),), costly=True,
                    kind="nmpc"))
register(Controller("mpc-oracle", "ocp.control.mpc:make_mpc_oracle", "NMPC (Ipopt, oracle)", (("color", "tab:red"),),
                    costly=True, kind="nmpc", causal=False))
register(Controller("ocp", "ocp.optimal.bounds", "OCP bound", (("color", "k"), ("ls", "--")), kind="bound", causal=False))
register(Controller("mpc-rti", "ocp.control.rti.controller:make_mpc_rti", "NMPC (RTI, causal)", (("color", "tab:purple"),),
                    options=("path",), kind="nmpc", realtime=True))
register(Controller("mpc-rti-oracle", "ocp.control.rti.controller:make_mpc_rti_oracle", "NMPC (RTI, oracle)",
                    (("color", "tab:brown"),), options=("path",), kind="nmpc", causal=False, realtime=True))
# classical baselines beyond the paper's gains (ocp.control.cascades)
register(Controller("pi-ff", "ocp.control.cascades:make_pi_ff", "PI + load-power feedforward",
                    (("color", "tab:olive"), ("ls", "-.")), depends=("ocp",), kind="cascade", realtime=True))
register(Controller("pi-tuned", "ocp.control.cascades:make_pi_tuned", "PI, fault-tuned gains",
                    (("color", "tab:cyan"), ("ls", "-.")), options=("gains",),
                    depends=("ocp", "rpb/checkpoints/pi-tuned.toml"), needs=("rpb/checkpoints/pi-tuned.toml",),
                    kind="cascade", realtime=True))
register(Controller("pi-tuned-ff", "ocp.control.cascades:make_pi_tuned_ff", "PI, fault-tuned gains + feedforward",
                    (("color", "tab:pink"), ("ls", "-.")), options=("gains",),
                    depends=("ocp", "rpb/checkpoints/pi-tuned-ff.toml"), needs=("rpb/checkpoints/pi-tuned-ff.toml",),
                    kind="cascade", realtime=True))
