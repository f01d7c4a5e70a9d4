"""The registry of controller kinds: the one way a name in a mission ("lmpc", "nmpc", ...) becomes a controller.

The flight loop (``selection``), the flight configuration (``config.controller_config``), the recipe's budget
and the benchmarks all pick a controller by its name; they ask here instead of each holding an
``if kind == "nmpc"`` and its own list of names. A kind registers itself at the end of its own module with
``register(ControllerKind(...))``. The built-in kinds' modules (``BUILTIN_MODULES``) are imported here on first
use through importlib, so this module imports no controller and every controller can import it without a
cycle. docs/controllers.md walks through adding a kind.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, get_args

from companion.control.types import Controller, MpcConfig
from companion.model.vehicle_model import VehicleModel

# The kinds a mission can name (companion/mission/schema.py, ``ControllerConfig.type``), in this order: the first
# is the one ``controller: auto`` starts with, and ``kinds()`` lists them first whatever was imported before.
BUILTIN_MODULES: dict[str, str] = {
    "lmpc": "companion.control.lmpc", "nmpc": "companion.control.nmpc", "mpcc": "companion.control.mpcc",
    "velocity_mpc": "companion.control.velocity_mpc", "feedforward": "companion.control.velocity_mpc",
}

Setpoint = Literal["attitude_thrust", "velocity"]
FLOWN_SETPOINTS: tuple[Setpoint, ...] = ("attitude_thrust", "velocity")  # what the flight loop sends
ControllerFactory = Callable[[VehicleModel, MpcConfig], Controller]
ConfigBuilder = Callable[..., MpcConfig]  # (mission, *, lockstep: bool, capped: bool) -> MpcConfig
_NAME = re.compile(r"[a-z][a-z0-9_]*\Z")
_RESERVED = frozenset({"auto"})  # the mission's "let the recipe choose", never a controller


class UnknownControllerKind(ValueError):
    """A controller name nobody registered; the message names the known ones."""

    def __init__(self, name: object, known: tuple[str, ...]) -> None:
        super().__init__(f"controller: unknown kind {name!r}; known kinds: {', '.join(known)}")
        self.name = name
        self.known = known


@dataclass(frozen=True)
class ControllerKind:
    """One kind of controller and what the rest of the system needs to know of it.

    ``factory(model, cfg)`` builds one (usually the class itself). ``sends``: the setpoint its ``ControlOutput``
    stands for; the fallback chain and the flight loop handle ``"attitude_thrust"`` only. ``recipe``: the
    AF/PFM recipe can judge it, i.e. it is a candidate of ``controller: auto`` (the recipe's rules compare
    exactly the LMPC and the NMPC, ``recipe.budget.CONTROLLERS``). ``warm_start``: it has
    ``warm_start(states, inputs, dt_s=, yaw_cmd_rad=)`` and is seeded with the other controller's heading-free
    plan when ``auto`` switches to it. ``config(mission, *, lockstep, capped)``: its flight configuration from
    the mission's controller block; ``None`` takes the shared one (``config.base_config``). ``contouring``: it
    follows a path, not the reference in time (``contouring.ContouringController``: ``follow`` and ``state``);
    the flight hands it the mission's path and flies the rest of the mission with another kind.
    """

    name: str
    factory: ControllerFactory
    summary: str
    sends: Setpoint = "attitude_thrust"
    recipe: bool = False
    warm_start: bool = False
    config: ConfigBuilder | None = None
    contouring: bool = False

    def build(self, model: VehicleModel, cfg: MpcConfig) -> Controller:
        """``factory(model, cfg)``, checked to carry this kind's name (the log and the recipe's plan use it)."""
        controller = self.factory(model, cfg)
        name = getattr(controller, "name", None)
        if name != self.name:
            raise TypeError(f"controller kind {self.name!r}: its factory built a controller named {name!r}")
        return controller


_KINDS: dict[str, ControllerKind] = {}


def register(kind: ControllerKind, *, replace: bool = False) -> ControllerKind:
    """Make ``kind`` known by its name; a second kind of the same name is an error unless ``replace``."""
    if not isinstance(kind, ControllerKind):
        raise TypeError(f"register: expected a ControllerKind, got {type(kind).__name__}")
    if not _NAME.match(kind.name) or kind.name in _RESERVED:
        raise ValueError(f"controller kind {kind.name!r}: a name is lower case [a-z][a-z0-9_]*, and not 'auto'")
    if kind.sends not in get_args(Setpoint):
        raise ValueError(f"controller kind {kind.name!r}: sends {kind.sends!r}, expected one of {get_args(Setpoint)}")
    if not callable(kind.factory) or (kind.config is not None and not callable(kind.config)):
        raise TypeError(f"controller kind {kind.name!r}: factory and config must be callables")
    if kind.name in _KINDS and not replace and _KINDS[kind.name] != kind:
        raise ValueError(f"controller kind {kind.name!r} is registered already (by {_KINDS[kind.name].factory!r})")
    _KINDS[kind.name] = kind
    return kind


def unregister(name: str) -> None:
    """Forget a kind (for tests that register their own). A built-in kind is not re-registered once its module
    has been imported: put it back with ``register(kind, replace=True)``."""
    _KINDS.pop(name, None)


def kinds() -> tuple[str, ...]:
    """Every known name: the built-in kinds in their order (imported or not), then the others as registered."""
    return (*BUILTIN_MODULES, *(name for name in _KINDS if name not in BUILTIN_MODULES))


def controller_kind(name: str) -> ControllerKind:
    """The registered kind ``name``, importing its built-in module the first time.

    An unknown name raises ``UnknownControllerKind`` (a ValueError naming the known kinds); a built-in module that
    fails to import raises its own error (``available`` turns that into a reason).
    """
    found = _KINDS.get(name) if isinstance(name, str) else None
    if found is not None:
        return found
    module = BUILTIN_MODULES.get(name) if isinstance(name, str) else None
    if module is None:
        raise UnknownControllerKind(name, kinds())
    importlib.import_module(module)  # its last lines register it
    found = _KINDS.get(name)
    if found is None:
        raise LookupError(f"{module} did not register the controller kind {name!r}")
    return found


def available(name: str) -> tuple[ControllerKind | None, str]:
    """(kind, "") if ``name`` can be built here, else (None, why not): for reports that go on without it."""
    module = BUILTIN_MODULES.get(name, "")
    try:
        return controller_kind(name), ""
    except UnknownControllerKind:
        raise
    except ModuleNotFoundError as exc:
        if exc.name != module:
            return None, f"{module} failed to import: {exc}"
        return None, f"{module} is not there (not written yet)"
    except Exception as exc:  # a module that is there but broken must not stop a plan or a benchmark
        return None, f"{module or name} failed to import: {type(exc).__name__}: {exc}"


def build_controller(name: str, model: VehicleModel, cfg: MpcConfig) -> Controller:
    """A new controller of kind ``name`` (bare: the flight wraps it in ``fallback.FallbackChain``)."""
    return controller_kind(name).build(model, cfg)


def recipe_kinds() -> tuple[str, ...]:
    """The kinds the recipe chooses between for ``controller: auto``, in ``kinds()`` order (imports them)."""
    return tuple(name for name in kinds() if controller_kind(name).recipe)

