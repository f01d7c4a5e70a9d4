"""The recipe (section III-D): rules, budget, segments; on shipped missions and small ones built here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from companion.mission.schema import load_mission, parse_mission
from companion.model.vehicle_model import load_vehicle_model
from companion.recipe.budget import SolveTiming, controller_config, measure
from companion.recipe.recipe import RecipeConfig, choose, natural_boundaries, segments

MISSIONS = Path(__file__).resolve().parents[2] / "missions"
MODEL = load_vehicle_model("default_quad")
CFG = RecipeConfig(solves=0)


def _timing(kind: str, available: bool = True, p99_share: float | None = None) -> dict[str, SolveTiming]:
    """Timings as a measurement would report them (data, so the rules can be exercised on any budget)."""
    rate = 40.0 if kind == "lmpc" else 20.0
    if p99_share is None:
        return {kind: SolveTiming(kind, available, "" if available else "not built", rate, 70, 0.6)}
    p99 = p99_share / rate
    return {kind: SolveTiming(kind, available, "", rate, 70, 0.6, solves=100, median_s=0.5 * p99, p99_s=p99,
                              max_s=p99, judged_s=p99)}


def _both(lmpc: dict | None = None, nmpc: dict | None = None) -> dict[str, SolveTiming]:
    return (lmpc or _timing("lmpc")) | (nmpc or _timing("nmpc"))


def _mission(name: str):
    return load_mission(MISSIONS / f"{name}.yaml")


def _with(name: str, **top: object):
    """A shipped mission with top-level / controller fields changed, through the real loader."""
    import yaml

    data = yaml.safe_load((MISSIONS / f"{name}.yaml").read_text())
    for key, value in top.items():
        if key == "max_error_matters":
            data["controller"]["max_error_matters"] = value
        else:
            data[key] = value
    return parse_mission(yaml.safe_dump(data), f"{name}-modified.yaml")


def test_af_threshold_picks_lmpc_then_nmpc() -> None:
    d3 = choose(_mission("lissajous_3"), MODEL, CFG, _both())
    d4 = choose(_mission("lissajous_4"), MODEL, CFG, _both())
    assert d3.metrics["lmpc"].af > 0.5 > d4.metrics["lmpc"].af
    assert (d3.controller, d3.rule) == ("lmpc", "af_high")
    assert (d4.controller, d4.rule) == ("nmpc", "af_low")
    assert "AF_LMPC" in d4.reason


def test_time_critical_waypoints_pick_nmpc() -> None:
    step = _mission("waypoint_step")
    assert step.time_critical
    d = choose(step, MODEL, CFG, _both())
    assert (d.controller, d.rule) == ("nmpc", "time_critical")
    calm = choose(_with("waypoint_step", time_critical=False), MODEL, CFG, _both())
    assert calm.controller == "lmpc"  # a step reference has zero acceleration: AF alone says LMPC


def test_max_error_matters_needs_pfm_above_30_percent() -> None:
    """Polygon (mild): AF_LMPC high (mostly cruising) but a negative PFM at the corners (Table V)."""
    plain = choose(_mission("polygon_mild"), MODEL, CFG, _both())
    assert plain.metrics["lmpc"].af > 0.5 and plain.metrics["lmpc"].pfm < 0.3
    assert plain.controller == "lmpc"
    strict = choose(_with("polygon_mild", max_error_matters=True), MODEL, CFG, _both())
    assert (strict.controller, strict.rule) == ("nmpc", "max_error_pfm_low")
    calm = choose(_with("lissajous_2", max_error_matters=True), MODEL, CFG, _both())
    assert calm.metrics["lmpc"].pfm > 0.3 and calm.controller == "lmpc"


def test_budget_rules() -> None:
    hard = _mission("lissajous_5")
    no_nmpc = choose(hard, MODEL, CFG, _both(nmpc=_timing("nmpc", available=False)))
    assert (no_nmpc.controller, no_nmpc.rule, no_nmpc.feasibility_choice) == ("lmpc", "budget_only_lmpc", "nmpc")
    assert "unavailable" in no_nmpc.reason
    slow_nmpc = choose(hard, MODEL, CFG, _both(lmpc=_timing("lmpc", p99_share=0.1),
                                               nmpc=_timing("nmpc", p99_share=0.9)))
    assert (slow_nmpc.controller, slow_nmpc.rule) == ("lmpc", "budget_only_lmpc")
    fits = choose(hard, MODEL, CFG, _both(lmpc=_timing("lmpc", p99_share=0.1), nmpc=_timing("nmpc", p99_share=0.5)))
    assert fits.controller == "nmpc"
    easy = _mission("lissajous_1")
    slow_lmpc = choose(easy, MODEL, CFG, _both(lmpc=_timing("lmpc", p99_share=0.9),
                                               nmpc=_timing("nmpc", p99_share=0.3)))
    assert (slow_lmpc.controller, slow_lmpc.rule, slow_lmpc.feasibility_choice) == ("nmpc", "budget_only_nmpc", "lmpc")


def test_measured_budget_is_consistent() -> None:
    mission = _mission("lissajous_2")
    t = measure(mission, MODEL, "lmpc", solves=40)
    assert t.available and t.solves == 40
    assert 0.0 < t.median_s <= t.p99_s <= t.max_s
    assert t.fits == (t.p99_s <= t.budget_fraction * t.dt_s)
    assert t.share_p99 == pytest.approx(t.p99_s * 40.0)
    assert t.judged_s == t.p99_s
    median = measure(mission, MODEL, "lmpc", solves=40, percentile=50.0)
    assert median.judged_s == median.median_s
    assert median.fits == (median.median_s <= 0.6 * median.dt_s)
    with pytest.raises(ValueError, match="solves"):
        measure(mission, MODEL, "lmpc", solves=-1)
    with pytest.raises(ValueError, match="percentile"):
        measure(mission, MODEL, "lmpc", solves=10, percentile=0.0)


def test_controller_config_gives_the_other_controller_the_paper_pair() -> None:
    mission = _mission("lissajous_2")  # file: lmpc at {40 Hz, 70}
    assert (controller_config(mission, "lmpc").rate_hz, controller_config(mission, "lmpc").horizon_steps) == (40, 70)
    assert (controller_config(mission, "nmpc").rate_hz, controller_config(mission, "nmpc").horizon_steps) == (20, 30)


POLYGON = """
name: fast_leg
controller: {type: auto}
trajectory:
  type: polygon
  vertices: [[-1.5, -1.5, 1.5], [1.5, -1.5, 1.5], [1.5, 1.5, 1.5], [-1.5, 1.5, 1.5]]
  speed_mps: [0.4, 2.0, 0.4, 0.4]
  acc_mps2: 2.0
  stop_s: 2.0
"""


def _polygon_times() -> list[float]:
    """Each leg: ramp w = v / a, cruise L / v, stop; boundaries at the middle of the interior stops."""
    t, ends = 0.0, []
    for v in (0.4, 2.0, 0.4, 0.4):
        t += v / 2.0 + 3.0 / v + 2.0
        ends.append(t)
    return [e - 1.0 for e in ends[:-1]]


def test_segments_switch_at_the_stops_of_a_polygon() -> None:
    mission = parse_mission(POLYGON, "fast_leg.yaml")
    bounds = natural_boundaries(mission.trajectory_obj(), CFG)
    np.testing.assert_allclose(bounds[1:-1], _polygon_times(), atol=0.011)
    segs = segments(mission, MODEL, CFG, _both())
    assert [s.decision.controller for s in segs] == ["lmpc", "nmpc", "lmpc"]  # the 2 m/s leg needs the NMPC
    cuts = _polygon_times()
    assert segs[1].t0_s == pytest.approx(cuts[0], abs=0.011) and segs[1].t1_s == pytest.approx(cuts[1], abs=0.011)
    assert segs[0].t0_s == 0.0 and segs[-1].t1_s == pytest.approx(mission.trajectory_obj().duration_s)
    whole = choose(mission, MODEL, CFG, _both())
    assert segs[1].decision.metrics["lmpc"].af < 0.5 < segs[0].decision.metrics["lmpc"].af
    assert min(s.decision.metrics["lmpc"].fm_mps2 for s in segs) == pytest.approx(whole.metrics["lmpc"].fm_mps2)


def test_repeats_and_long_tracks_are_cut_and_merged_back() -> None:
    liss = _with("lissajous_2", trajectory={**_mission("lissajous_2").trajectory.model_dump(), "repeats": 3})
    traj = liss.trajectory_obj()
    period = traj.duration_s / 3
    np.testing.assert_allclose(natural_boundaries(traj, CFG), [0.0, period, 2 * period, 3 * period])
    segs = segments(liss, MODEL, CFG, _both())
    assert len(segs) == 1 and segs[0].decision.controller == "lmpc"  # same choice everywhere: one segment
    hover = parse_mission("name: h\ntrajectory: {type: hover, position_enu_m: [0, 0, 1], duration_s: 150}\n")
    np.testing.assert_allclose(natural_boundaries(hover.trajectory_obj(), CFG), [0.0, 50.0, 100.0, 150.0])
    d = choose(hover, MODEL, CFG, _both())
    assert d.metrics["lmpc"].pfm == pytest.approx(1.0) and d.metrics["lmpc"].af == pytest.approx(1.0)


def test_recipe_config_errors_name_the_field() -> None:
    with pytest.raises(ValidationError, match="lmpc_small_angle_rad"):
        RecipeConfig(lmpc_small_angle_rad=-0.1)
    with pytest.raises(ValidationError, match="solves"):
        RecipeConfig(solves=-3)


def test_drag_frame_demand_counts_the_drag_of_a_cruise() -> None:
    """Cruising east at 1.1 m/s (a = 0): the demand is D v / m inside the LMPC's cylinder of radius g theta_L.

    Demand frame: AF = PFM = (R - |D v| / m) / R (the nearest boundary straight ahead, measured from hover);
    shifted frame: the ratio |0 - q| / |q| is 1 for every q, so AF = 100 % whatever the drag. FM is the same.
    """
    from companion.recipe.recipe import ReferenceAccelerations, evaluate, mission_sets

    n, v = 50, 1.1
    ref = ReferenceAccelerations(np.linspace(0.0, 1.0, n), np.zeros((n, 3)), np.tile([v, 0.0, 0.0], (n, 1)),
                                 np.full(n, 1.0 / n))
    sets = mission_sets(_mission("lissajous_1"), MODEL, CFG)
    radius = sets.lmpc.radius
    drag = MODEL.drag[0] * v / MODEL.mass_kg
    demand = evaluate(sets, MODEL, ref, "demand")["lmpc"]
    shifted = evaluate(sets, MODEL, ref, "shifted")["lmpc"]
    assert demand.af == pytest.approx((radius - drag) / radius, rel=1e-6)
    assert demand.pfm == pytest.approx((radius - drag) / radius, rel=1e-6)
    assert shifted.af == pytest.approx(1.0, rel=1e-6)
    assert demand.fm_mps2 == pytest.approx(shifted.fm_mps2) == pytest.approx(radius - drag)
    # p* and q* are accelerations in both frames: p* = 0 here, q* on the shifted set's boundary
    np.testing.assert_allclose(demand.worst_acc_enu_mps2, 0.0, atol=1e-12)
    np.testing.assert_allclose(demand.worst_boundary_enu_mps2, shifted.worst_boundary_enu_mps2, atol=1e-9)
    with pytest.raises(ValueError, match="drag_frame"):
        evaluate(sets, MODEL, ref, "sideways")
    with pytest.raises(ValidationError, match="drag_frame"):
        RecipeConfig(drag_frame="sideways")


def test_polygon_agile_af_lmpc_in_the_demand_frame() -> None:
    """docs/recipe.md's polygon (agile) analysis: the demand frame lowers AF_LMPC from 87 % to 71 %."""
    mission = _mission("polygon_agile")
    demand = choose(mission, MODEL, CFG, _both()).metrics["lmpc"].af
    shifted = choose(mission, MODEL, RecipeConfig(solves=0, drag_frame="shifted"), _both()).metrics["lmpc"].af
    assert demand == pytest.approx(0.714, abs=0.005) and shifted == pytest.approx(0.872, abs=0.005)
