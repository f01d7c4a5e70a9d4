"""The recipe for a contouring (MPCC) mission (companion.recipe.contouring): v_max(s) of its path against the
MPCC's achievable set, where max_progress_mps exceeds it, and the lap time lower bound; and `mpcflight plan`
printing it. Expected values come from the closed forms of a circle: kappa = 1 / r, v_max = sqrt(a_lat r)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.mission.paths import ArcLengthPath
from companion.mission.schema import parse_mission
from companion.model.vehicle_model import GRAVITY_MPS2, load_vehicle_model
from companion.recipe.contouring import contouring_plan, speed_limits
from companion.recipe.sets import TiltedThrustShell

ROOT = Path(__file__).resolve().parents[2]
MODEL = load_vehicle_model("default_quad")
NO_DRAG = MODEL.model_copy(update={"drag_lin_n_per_mps": (0.0, 0.0, 0.0)})


def _mission(trajectory: dict, **mpcc) -> str:
    return yaml.safe_dump({"name": "mpcc_test", "vehicle_model": "default_quad",
                           "controller": {"type": "mpcc", "mpcc": mpcc}, "trajectory": trajectory})


def _circle(radius_m: float, **mpcc):
    traj = {"type": "circle", "centre_enu_m": [0.0, 0.0, 1.5], "radius_m": radius_m, "period_s": 10.0,
            "repeats": 2}
    return parse_mission(_mission(traj, **mpcc))


def test_tight_circle_is_feasible_only_slowly_sqrt_of_a_lat_r() -> None:
    radius = 0.3
    plan = contouring_plan(_circle(radius, max_progress_mps=5.0), NO_DRAG)
    g, tilt = GRAVITY_MPS2, plan.max_tilt_rad
    a_lat = min(g * math.tan(tilt), math.sqrt((plan.thrust_n[1] / NO_DRAG.mass_kg) ** 2 - g * g))
    assert plan.a_lat_mps2 == pytest.approx(a_lat, rel=1e-9)
    assert plan.kappa_max_per_m == pytest.approx(1 / radius, rel=1e-3)
    v = math.sqrt(a_lat * radius)  # 1.72 m/s on the default quadrotor: far below the 5 m/s cap
    assert plan.v_max_min_mps == pytest.approx(v, rel=2e-3)
    assert np.nanmax(plan.v_max_mps) == pytest.approx(v, rel=2e-3)  # the same all the way round
    assert plan.slow_fraction == pytest.approx(1.0) and len(plan.slow) == 1
    assert plan.slow[0].min_v_max_mps == pytest.approx(v, rel=2e-3)
    length = 2 * math.pi * radius
    assert plan.length_m == pytest.approx(length, rel=1e-4) and plan.laps == pytest.approx(2.0)
    assert plan.lap_time_lower_bound_s == pytest.approx(length / v, rel=3e-3)
    assert plan.track_time_lower_bound_s == pytest.approx(2 * length / v, rel=3e-3)


def test_drag_lowers_v_max_and_a_wide_circle_is_held_by_the_caps() -> None:
    tight = contouring_plan(_circle(0.3, max_progress_mps=5.0), MODEL)
    assert tight.v_max_min_mps < contouring_plan(_circle(0.3, max_progress_mps=5.0), NO_DRAG).v_max_min_mps
    # d = v^2 / r (normal) + D v / m (along): |d| = a_lat at v_max
    v, d_per_kg = tight.v_max_min_mps, MODEL.drag[0] / MODEL.mass_kg
    assert math.hypot(v * v / 0.3, d_per_kg * v) == pytest.approx(tight.a_lat_mps2, rel=2e-3)
    wide = contouring_plan(_circle(3.0, max_progress_mps=1.2), MODEL)
    assert wide.v_max_min_mps > 4.0 and wide.slow == () and wide.slow_fraction == 0.0
    assert wide.lap_time_lower_bound_s == pytest.approx(wide.length_m / 1.2, rel=1e-3)  # the cap binds
    boxed = contouring_plan(_circle(3.0, max_progress_mps=5.0, max_speed_mps=1.0), MODEL)
    # the speed box per axis: along a tangent at angle a the speed is 1 / max(|cos a|, |sin a|), up to sqrt(2)
    a = np.linspace(0.0, 2 * math.pi, 200_001)
    expect = np.trapezoid(np.maximum(np.abs(np.cos(a)), np.abs(np.sin(a))), a) * 3.0 / 1.0
    assert boxed.lap_time_lower_bound_s == pytest.approx(expect, rel=1e-3)


def test_figure_eight_lobes_are_where_a_high_progress_cap_is_too_fast() -> None:
    traj = {"type": "lissajous", "centre_enu_m": [0.0, 0.0, 1.5], "amplitude_m": [1.5, 0.5, 0.0],
            "omega_radps": [math.pi / 4, math.pi / 2, 0.0], "duration_s": 8.0}
    plan = contouring_plan(parse_mission(_mission(traj, max_progress_mps=3.0)), MODEL)
    assert 0.0 < plan.slow_fraction < 1.0 and len(plan.slow) >= 2  # the two lobes' ends
    assert plan.v_max_min_mps == pytest.approx(math.sqrt(plan.a_lat_mps2 / plan.kappa_max_per_m), rel=0.02)
    for span in plan.slow:
        inside = (plan.s_m >= span.s0_m) & (plan.s_m <= span.s1_m)
        assert np.all(plan.v_max_mps[inside] < 3.0)
    assert plan.lap_time_lower_bound_s > plan.length_m / 3.0


def test_speed_limits_on_a_straight_line_without_drag_are_unbounded() -> None:
    line = ArcLengthPath.from_waypoints([[0.0, 0.0, 1.0], [5.0, 0.0, 1.0]])
    shell = TiltedThrustShell(np.array([0.0, 0.0, -GRAVITY_MPS2]), 2.0, 16.0, 0.785)
    v = speed_limits(line, shell, np.zeros(3), np.linspace(0.0, 5.0, 11))
    assert np.all(np.isinf(v))
    dragged = speed_limits(line, shell, np.array([0.5, 0.5, 0.3]), np.linspace(0.0, 5.0, 11))
    assert dragged == pytest.approx(np.full(11, shell.horizontal_section(0.0)[1] / 0.5), rel=1e-6)


def test_plan_prints_the_mpcc_section(tmp_path: Path) -> None:
    mission = tmp_path / "tight.yaml"
    traj = {"type": "circle", "centre_enu_m": [0.0, 0.0, 1.5], "radius_m": 0.3, "period_s": 4.0}
    mission.write_text(_mission(traj, max_progress_mps=3.0))
    run = [sys.executable, "-m", "mpcflight", "plan", str(mission), "--solves", "0"]
    text = subprocess.run(run, capture_output=True, text=True, cwd=ROOT, timeout=240)
    assert text.returncode == 0, text.stderr
    assert "MPCC path 1.88 m" in text.stdout and "exceeds v_max(s) on 100 % of the lap" in text.stdout
    assert "lap time lower bound" in text.stdout
    js = subprocess.run([*run, "--json"], capture_output=True, text=True, cwd=ROOT, timeout=240)
    c = json.loads(js.stdout)["missions"][0]["contouring"]
    assert c["v_max_min_mps"] < 1.8 and c["slow_fraction"] == pytest.approx(1.0)
