"""The controller registry: the known kinds, the error for an unknown one, every builder going through it, and a
controller registered from outside (the template, a test's own) built, wrapped and flown in the closed loop."""

from __future__ import annotations

import subprocess
import sys
import typing
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from companion.control import registry
from companion.control.closed_loop import fly, lissajous, window
from companion.control.config import LMPC_REALTIME_MAX_ITER, controller_config
from companion.control.fallback import FallbackChain, VelocityChain, build_chain
from companion.control.lmpc import LinearMpc
from companion.control.nmpc import NonlinearMpc
from companion.control.registry import ControllerKind, UnknownControllerKind, build_controller, controller_kind
from companion.control.template import TemplateController
from companion.control.types import ControlOutput, MpcConfig, ReferenceWindow
from companion.flight.selection import ControllerSelection
from companion.mission.schema import PAPER_PAIRS, ControllerConfig, load_mission
from companion.model.small_angle import small_angle_tilt_rad
from companion.model.vehicle_model import load_vehicle_model
from companion.recipe.budget import CONTROLLERS as RECIPE_CONTROLLERS
from companion.recipe.budget import measure
from mpcflight.bench.problem import our_controllers

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = ROOT / "missions"
MODEL = load_vehicle_model("default_quad")
TRUTH = MODEL.model_copy(update={"mass_kg": 1.1 * MODEL.mass_kg,
                                 "drag_lin_n_per_mps": tuple(1.1 * d for d in MODEL.drag_lin_n_per_mps)})
LISSAJOUS = lissajous(amp_m=(1.4, 0.25, 0.1), omega_radps=(0.5, 1.0, 0.5), center_m=(0.0, 0.0, 1.5))
WIND_N = np.array([0.4, -0.3, 0.1])
CFG = MpcConfig(rate_hz=40.0, horizon_steps=20)


def _start() -> np.ndarray:
    return np.concatenate([LISSAJOUS(np.array(0.0))[0], np.zeros(6)])


@pytest.fixture
def scratch_kinds() -> Iterator[list[str]]:
    """Names registered by a test, forgotten afterwards so that no other test sees them."""
    names: list[str] = []
    yield names
    for name in names:
        registry.unregister(name)


# --- the known kinds -----------------------------------------------------------------------------------------


def test_the_builtin_kinds_are_the_missions_and_come_first() -> None:
    schema_kinds = set(typing.get_args(ControllerConfig.model_fields["type"].annotation)) - {"auto"}
    assert tuple(registry.BUILTIN_MODULES) == ("lmpc", "nmpc", "mpcc", "velocity_mpc", "feedforward")
    assert set(registry.BUILTIN_MODULES) == schema_kinds, "a kind a mission can name is a registered built-in"
    assert registry.kinds()[:3] == ("lmpc", "nmpc", "mpcc")
    assert set(PAPER_PAIRS) >= schema_kinds, "every kind has its tuned (rate, horizon) pair"
    for name in registry.BUILTIN_MODULES:
        kind = controller_kind(name)
        sends = "velocity" if name in ("velocity_mpc", "feedforward") else "attitude_thrust"
        assert kind.name == name and kind.sends == sends and kind.summary


def test_what_each_builtin_kind_declares() -> None:
    lmpc, nmpc = controller_kind("lmpc"), controller_kind("nmpc")
    assert (lmpc.factory, lmpc.recipe, lmpc.warm_start) == (LinearMpc, True, False)
    assert (nmpc.factory, nmpc.recipe, nmpc.warm_start) == (NonlinearMpc, True, True)
    assert lmpc.config is not None and nmpc.config is None  # the NMPC flies the shared configuration
    mpcc = controller_kind("mpcc")
    assert (mpcc.contouring, mpcc.recipe, mpcc.warm_start) == (True, False, False)
    assert not lmpc.contouring and not nmpc.contouring
    assert registry.recipe_kinds() == RECIPE_CONTROLLERS == ("lmpc", "nmpc"), "the recipe's rules judge this pair"


def test_the_registry_imports_no_controller_until_asked() -> None:
    code = ("import sys, companion.control.registry as r; "
            "print(any(m in sys.modules for m in r.BUILTIN_MODULES.values())); r.controller_kind('lmpc'); "
            "print('companion.control.lmpc' in sys.modules, 'companion.control.nmpc' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "True", "False"]


# --- unknown kinds and registration rules --------------------------------------------------------------------


def test_an_unknown_kind_names_the_known_ones() -> None:
    known = r"known kinds: lmpc, nmpc, mpcc, velocity_mpc, feedforward"
    with pytest.raises(UnknownControllerKind, match=r"unknown kind 'pid'; " + known) as err:
        controller_kind("pid")
    assert isinstance(err.value, ValueError) and err.value.known[:3] == ("lmpc", "nmpc", "mpcc")
    with pytest.raises(ValueError, match="known kinds: lmpc, nmpc, mpcc"):
        build_controller("pid_velocity", MODEL, CFG)
    with pytest.raises(ValueError, match="known kinds: lmpc, nmpc, mpcc"):
        controller_config(load_mission(MISSIONS / "lissajous_2.yaml"), "pid")
    with pytest.raises(ValueError, match="known kinds"):
        registry.available("pid")


def test_registration_refuses_a_second_kind_of_a_name_and_bad_entries(scratch_kinds: list[str]) -> None:
    with pytest.raises(ValueError, match="registered already"):
        registry.register(ControllerKind(name="lmpc", factory=TemplateController, summary="impostor"))
    assert controller_kind("lmpc").factory is LinearMpc
    with pytest.raises(ValueError, match="not 'auto'"):
        registry.register(ControllerKind(name="auto", factory=TemplateController, summary="x"))
    with pytest.raises(ValueError, match="lower case"):
        registry.register(ControllerKind(name="My MPC", factory=TemplateController, summary="x"))
    with pytest.raises(ValueError, match="sends"):
        registry.register(ControllerKind(name="bad", factory=TemplateController, summary="x", sends="rates"))  # type: ignore[arg-type]
    assert "bad" not in registry.kinds()
    scratch_kinds.append("misnamed")
    registry.register(ControllerKind(name="misnamed", factory=TemplateController, summary="its class says template"))
    with pytest.raises(TypeError, match="named 'template'"):
        build_controller("misnamed", MODEL, CFG)


# --- every builder goes through the registry and builds what it built before ------------------------------------


def test_building_through_the_registry_gives_the_same_controllers() -> None:
    assert type(build_controller("lmpc", MODEL, CFG)) is LinearMpc
    assert type(build_controller("nmpc", MODEL, MpcConfig(rate_hz=20.0, horizon_steps=10))) is NonlinearMpc
    chain = build_chain("lmpc", MODEL, CFG)
    assert isinstance(chain, FallbackChain) and type(chain.primary) is LinearMpc and chain.name == "lmpc+fallback"
    assert {name: make(MODEL, CFG).name for name, make in our_controllers().items()} == {"lmpc": "lmpc", "nmpc": "nmpc"}


def test_the_flight_configurations_are_the_kinds_own() -> None:
    mission = load_mission(MISSIONS / "lissajous_2.yaml")
    real, uncapped = controller_config(mission, "lmpc"), controller_config(mission, "lmpc", capped=False)
    lock = controller_config(mission, "lmpc", lockstep=True)
    assert real.max_tilt_rad == uncapped.max_tilt_rad == lock.max_tilt_rad == small_angle_tilt_rad()
    assert (real.qp.max_iter, real.qp.time_limit_s) == (LMPC_REALTIME_MAX_ITER, "budget")
    assert (uncapped.qp.max_iter, uncapped.qp.time_limit_s) == (1000, "budget")
    assert (lock.qp.time_limit_s, lock.solve_budget_fraction) == (0.0, float("inf"))
    nmpc = controller_config(mission, "nmpc")
    assert (nmpc.rate_hz, nmpc.horizon_steps, nmpc.max_tilt_rad, nmpc.qp.max_iter) == (20.0, 30, None, 1000)


def test_the_selection_builds_the_missions_kinds_and_seeds_the_nmpc_at_a_switch() -> None:
    fixed = ControllerSelection(load_mission(MISSIONS / "lissajous_2.yaml"), MODEL, lockstep=True)
    assert fixed.kinds == ("lmpc",) and type(fixed.chain.primary) is LinearMpc
    mission = load_mission(MISSIONS / "polygon_agile.yaml")  # controller: auto
    sel = ControllerSelection(mission, load_vehicle_model(mission.vehicle_model_path()), lockstep=True)
    assert sel.kinds == ("lmpc", "nmpc") and sel.active == "lmpc"
    assert {k: type(c.primary) for k, c in sel.chains.items()} == {"lmpc": LinearMpc, "nmpc": NonlinearMpc}
    x0 = np.array([0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])

    def hover(t0_s: float) -> ReferenceWindow:
        return ReferenceWindow.hover(x0[:3], sel.cfg.horizon_steps, sel.cfg.dt_s, t0_s)

    for k in range(3):
        sel.chain.solve(x0, np.zeros(3), hover(k * sel.cfg.dt_s))
    sel.switch("nmpc", yaw_cmd_rad=0.0)  # registered warm_start=True: seeded with the LMPC's shifted plan
    out = sel.chain.solve(x0, np.zeros(3), hover(0.1))
    assert out.info["guess"] == "warm_start" and out.fallback_level == 0


def test_the_recipes_budget_builds_through_the_registry() -> None:
    mission = load_mission(MISSIONS / "lissajous_2.yaml")
    assert measure(mission, MODEL, "lmpc", solves=0).available
    original = controller_kind("lmpc")
    registry.register(ControllerKind(name="lmpc", factory=_broken, summary="fails to build"), replace=True)
    try:
        timing = measure(mission, MODEL, "lmpc", solves=0)
    finally:
        registry.register(original, replace=True)
    assert not timing.available and "could not be built: RuntimeError: no solver here" in timing.note
    assert controller_kind("lmpc").factory is LinearMpc


def _broken(model: object, cfg: object) -> TemplateController:
    raise RuntimeError("no solver here")


# --- a controller registered from outside: built, wrapped, flown ----------------------------------------------


def test_the_template_is_registered_and_tracks_in_the_closed_loop() -> None:
    kind = controller_kind("template")
    assert "template" in registry.kinds() and not kind.recipe and kind.sends == "attitude_thrust"
    controller = build_controller("template", MODEL, CFG)
    assert type(controller) is TemplateController
    res = fly(controller, MODEL, TRUTH, LISSAJOUS, _start(), duration_s=8.0, ext_force_enu_n=WIND_N)
    assert res.rmse_m(after_s=3.0) < 0.02, "an LQR about the reference trim tracks the Lissajous to centimetres"
    last = res.outputs[-1]
    assert last.controller == "template" and last.status == "solved"
    assert last.predicted_pos_enu_m.shape == (CFG.horizon_steps + 1, 3)
    assert last.predicted_inputs.shape == (CFG.horizon_steps, 3)


class _FlakyTemplate(TemplateController):
    """The template under another name, raising on every fourth tick: the fallback chain must take over."""

    name = "flaky_template"

    def __init__(self, model: object, cfg: MpcConfig) -> None:
        super().__init__(model, cfg)  # type: ignore[arg-type]
        self.ticks = 0

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        self.ticks += 1
        if self.ticks % 4 == 0:
            raise RuntimeError("solver crashed")
        return super().solve(x0, dist_enu_n, ref)


def test_a_registered_controller_flies_in_its_fallback_chain(scratch_kinds: list[str]) -> None:
    scratch_kinds.append("flaky_template")
    registry.register(ControllerKind(name="flaky_template", factory=_FlakyTemplate, summary="a test's controller"))
    assert registry.kinds()[-1] == "flaky_template"
    chain = build_chain("flaky_template", MODEL, CFG)
    res = fly(chain, MODEL, TRUTH, LISSAJOUS, _start(), duration_s=6.0, ext_force_enu_n=WIND_N)
    assert chain.counts[1] == len(res.outputs) // 4 and chain.counts[0] == len(res.outputs) - chain.counts[1]
    replayed = [o for o in res.outputs if o.fallback_level == 1]
    assert replayed and all(o.controller == "flaky_template:shifted_plan" for o in replayed)
    assert "exception in flaky_template: RuntimeError" in replayed[0].fallback_reason
    assert res.rmse_m(after_s=3.0) < 0.03, "the replayed plan (its heading-free form) flies on between solves"


def test_a_kind_that_sends_velocity_flies_in_the_velocity_chain(scratch_kinds: list[str]) -> None:
    """A velocity kind gets the velocity chain; one that hands out no velocity command falls back to a stop."""
    class _NoVelocity(TemplateController):  # an attitude controller registered as a velocity kind
        name = "velocity_test"

    scratch_kinds.append("velocity_test")
    registry.register(ControllerKind(name="velocity_test", factory=_NoVelocity, summary="x", sends="velocity"))
    chain = build_chain("velocity_test", MODEL, CFG)
    assert isinstance(chain, VelocityChain)
    out = chain.solve(_start(), np.zeros(3), window(LISSAJOUS, 0.0, CFG.dt_s, CFG.horizon_steps))
    assert out.fallback_level == VelocityChain.STOP_LEVEL and "no finite velocity command" in out.fallback_reason
    assert np.array_equal(out.vel_cmd_enu_mps, np.zeros(3)) and out.controller == "velocity_test:stop"
    assert out.att_cmd_rad[:2].tolist() == [0.0, 0.0] and out.thrust_n == pytest.approx(MODEL.mass_kg * 9.80665)
