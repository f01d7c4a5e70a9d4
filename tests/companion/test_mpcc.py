"""MPCC (companion/control/mpcc.py) in the in-process closed loop on eq. 1: progress along the path, laps, the
path's end, the speed / accuracy trade-off of the progress reward, its configuration from a mission and the
errors it refuses with."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control import closed_loop
from companion.control.config import controller_config
from companion.control.contouring import MpccConfig
from companion.control.fallback import build_chain
from companion.control.mpcc import ContouringMpc
from companion.mission.paths import ArcLengthPath, contouring_path
from companion.mission.schema import MissionError, parse_mission
from companion.mission.trajectories import Lissajous, Placed
from companion.model.vehicle_model import load_vehicle_model

MODEL = load_vehicle_model("default_quad")
OMEGA = 2.0 * np.pi / 8.0
FIGURE_EIGHT = Lissajous([0.0, 0.0, 1.5], (1.5, 0.5, 0.0), (OMEGA, 2.0 * OMEGA, 0.0), (0.0, 0.0, 0.0), 8.0)
START = np.array([0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def _anywhere(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A reference in time the MPCC does not track (it reads only the window's times and yaw)."""
    shape = (*np.shape(t_s), 3)
    return np.broadcast_to([5.0, 5.0, 5.0], shape), np.zeros(shape), np.zeros(shape)


def _fly(path: ArcLengthPath, end_m: float, seconds: float, x0: np.ndarray = START, **cfg: float
         ) -> tuple[closed_loop.ClosedLoopResult, np.ndarray, ContouringMpc]:
    ctl = ContouringMpc(MODEL, MpccConfig(rate_hz=20.0, horizon_steps=50, **cfg))
    ctl.follow(path, end_m)
    res = closed_loop.fly(ctl, MODEL, MODEL, _anywhere, x0, seconds)
    progress = np.array([o.info["progress_m"] for o in res.outputs])
    return res, progress, ctl


def _lap_times(t_s: np.ndarray, progress_m: np.ndarray, length_m: float, laps: int) -> np.ndarray:
    return np.array([t_s[np.argmax(progress_m >= k * length_m - 0.02)] for k in range(1, laps + 1)])


def test_progress_is_monotone_lap_after_lap_and_the_figure_eight_is_flown_closely() -> None:
    path = ArcLengthPath.from_trajectory(FIGURE_EIGHT)
    res, progress, ctl = _fly(path, 2.0 * path.length_m, 9.0)
    assert {o.status for o in res.outputs} == {"solved"}
    assert abs(progress[0]) < 1e-3  # the start of a closed path is s = 0, not a lap already flown
    assert np.min(np.diff(progress)) > -5e-3, "progress runs forward"
    assert progress[-1] == pytest.approx(2.0 * path.length_m, abs=0.02)
    assert ctl.state is not None and ctl.state.done and ctl.state.lap == 2
    laps = _lap_times(res.t_s, progress, path.length_m, 2)
    assert 2.5 < laps[1] - laps[0] < 5.0  # 7.7 m inside 90 % of the tilt limit, stopping at the end
    contour = path.errors(res.pos_enu_m, progress).contour_m
    assert np.mean(contour) < 0.02 and np.max(contour) < 0.08
    tilt = np.arccos(np.cos(res.att_rad[:, 0]) * np.cos(res.att_rad[:, 1]))
    assert np.max(tilt) <= MODEL.limits.max_tilt_rad + 1e-6


def test_the_end_of_an_open_path_stops_the_vehicle_there() -> None:
    path = ArcLengthPath.from_waypoints([[0.0, 0.0, 1.5], [1.5, 0.0, 1.5], [2.0, 1.0, 1.5]])
    res, progress, ctl = _fly(path, path.length_m, 8.0)
    assert np.max(progress) <= path.length_m + 1e-6
    assert np.min(np.diff(progress)) > -5e-3
    assert np.linalg.norm(res.vel_enu_mps[-1]) < 0.05
    assert np.linalg.norm(res.pos_enu_m[-1] - path.position(path.length_m)) < 0.02
    assert ctl.state is not None and ctl.state.done
    assert ctl.state.progress_rate_mps < 0.05


def test_more_progress_reward_flies_faster_and_less_closely() -> None:
    path = ArcLengthPath.from_trajectory(FIGURE_EIGHT)
    runs = {}
    for beta in (2.0, 20.0):
        res, progress, _ = _fly(path, 2.0 * path.length_m, 12.0, progress_reward=beta)
        assert progress[-1] > 2.0 * path.length_m - 0.02, f"beta {beta}: two laps in 12 s"
        laps = _lap_times(res.t_s, progress, path.length_m, 2)
        second = (progress >= path.length_m) & (progress < 2.0 * path.length_m)
        runs[beta] = (laps[1] - laps[0], float(np.mean(path.errors(res.pos_enu_m, progress).contour_m[second])))
    (slow_lap, slow_err), (fast_lap, fast_err) = runs[2.0], runs[20.0]
    assert fast_lap < slow_lap and fast_err > slow_err


def test_a_constant_side_force_is_held_off_the_path_by_the_disturbance_estimate() -> None:
    path = ArcLengthPath.from_waypoints([[0.0, 0.0, 1.5], [3.0, 0.0, 1.5]])
    ctl = ContouringMpc(MODEL, MpccConfig(rate_hz=20.0, horizon_steps=50))
    ctl.follow(path, path.length_m)
    res = closed_loop.fly(ctl, MODEL, MODEL, _anywhere, START, 6.0, ext_force_enu_n=np.array([0.0, 1.5, -0.5]))
    progress = np.array([o.info["progress_m"] for o in res.outputs])
    assert np.max(path.errors(res.pos_enu_m, progress).contour_m) < 0.03
    assert np.linalg.norm(res.pos_enu_m[-1] - [3.0, 0.0, 1.5]) < 0.03


def test_it_flies_inside_its_fallback_chain_and_refuses_without_a_path() -> None:
    cfg = MpccConfig(rate_hz=20.0, horizon_steps=50)
    chain = build_chain("mpcc", MODEL, cfg)
    window = closed_loop.window(_anywhere, 0.0, cfg.dt_s, cfg.horizon_steps)
    out = chain.solve(START, np.zeros(3), window)
    assert out.fallback_level > 0 and "no path to follow" in out.fallback_reason
    chain.primary.follow(ArcLengthPath.from_waypoints([[0, 0, 1.5], [2, 0, 1.5]]), 2.0)
    chain.reset()
    window = closed_loop.window(_anywhere, cfg.dt_s, cfg.dt_s, cfg.horizon_steps)
    out = chain.solve(START, np.zeros(3), window)
    assert out.fallback_level == 0 and out.controller == "mpcc" and out.predicted_inputs.shape == (50, 3)
    assert out.att_cmd_rad[1] > 0.0  # pitching forward along +x (ENU, nose east)


def test_follow_refuses_what_it_cannot_fly() -> None:
    ctl = ContouringMpc(MODEL, MpccConfig(rate_hz=20.0, horizon_steps=20))
    line = ArcLengthPath.from_waypoints([[0, 0, 1], [1, 0, 1]])
    with pytest.raises(ValueError, match="past the open path's end"):
        ctl.follow(line, 2.0)
    with pytest.raises(ValueError, match="end_m"):
        ctl.follow(line, float("nan"))
    with pytest.raises(TypeError, match="ArcLengthPath"):
        ctl.follow([[0, 0, 1], [1, 0, 1]], 1.0)  # type: ignore[arg-type]


MPCC_MISSION = """
name: mpcc_square
controller:
  type: mpcc
  mpcc: {q_contour: 500.0, progress_reward: 8.0, r_rate_att: [4.0, 5.0], max_progress_mps: 2.5, max_speed_mps: 3.0}
trajectory:
  type: path
  waypoints_enu_m: [[0, 0, 1.5], [1, 0, 1.5], [1, 1, 1.5], [0, 1, 1.5]]
  closed: true
  repeats: 2
"""


def test_the_missions_block_is_the_controllers_configuration() -> None:
    mission = parse_mission(MPCC_MISSION)
    cfg = controller_config(mission, "mpcc", lockstep=True)
    assert isinstance(cfg, MpccConfig)
    assert (cfg.rate_hz, cfg.horizon_steps) == (20.0, 50)  # seed 000's N = 50 at 0.05 s
    assert (cfg.q_contour, cfg.progress_reward, cfg.r_rate_att) == (500.0, 8.0, (4.0, 5.0))
    assert (cfg.max_progress_mps, cfg.max_speed_mps) == (2.5, 3.0)
    assert cfg.q_lag == MpccConfig().q_lag  # unset: the tuned default
    path, end_m = contouring_path(mission.trajectory_obj())
    assert path.closed and end_m == pytest.approx(2.0 * path.length_m)
    placed, _ = contouring_path(Placed(mission.trajectory_obj(), [1.0, 2.0, 0.5]))
    assert np.allclose(placed.position(0.3), path.position(0.3) + np.array([1.0, 2.0, 0.5]))


@pytest.mark.parametrize(("change", "field", "message"), [
    (("q_contour: 500.0", "q_contur: 500.0"), "controller.mpcc.q_contur", "did you mean 'q_contour'"),
    (("max_speed_mps: 3.0}", "max_speed_mps: 3.0, approach: pid}"), "controller.mpcc.approach",
     "must be one of nmpc, lmpc, got 'pid'"),
    (("closed: true", "closed: false"), "trajectory.repeats", "need a closed path"),
    (("max_progress_mps: 2.5", "max_progress_mps: -1.0"), "controller.mpcc.max_progress_mps", "must be > 0"),
    (("waypoints_enu_m: [[0, 0, 1.5], [1, 0, 1.5], [1, 1, 1.5], [0, 1, 1.5]]", "waypoints_enu_m: [[0, 0, 1.5]]"),
     "trajectory", "at least 2"),
])
def test_the_schema_names_the_field_at_fault(change: tuple[str, str], field: str, message: str) -> None:
    text = MPCC_MISSION.replace(*change)
    assert text != MPCC_MISSION
    with pytest.raises(MissionError) as err:
        parse_mission(text)
    assert field in str(err.value) and message in str(err.value)


def test_a_steady_offset_at_the_end_still_ends_the_path() -> None:
    """A force the controller is not told of (a wrong disturbance estimate, PX4 SIH's end) leaves the vehicle
    short of the end: slow there, with the plan arrived and its progress stopped, the path is done all the same."""
    path = ArcLengthPath.from_waypoints([[0.0, 0.0, 1.5], [2.0, 0.0, 1.5]])
    ctl = ContouringMpc(MODEL, MpccConfig(rate_hz=20.0, horizon_steps=50))
    ctl.follow(path, path.length_m)
    x, push = START.copy(), np.array([-1.2, 0.0, 0.0])  # against the direction of flight, unknown to the MPCC
    for k in range(200):
        window = closed_loop.window(_anywhere, k * ctl.dt_s, ctl.dt_s, ctl.horizon_steps)
        out = ctl.solve(x, np.zeros(3), window)
        for _ in range(50):
            x = closed_loop.rk4_step(MODEL, x, out.att_cmd_rad, out.thrust_n, push, ctl.dt_s / 50)
    state = ctl.state
    assert state is not None and state.done
    assert 0.02 < path.length_m - state.progress_m < 0.5  # short of the end: not the 2 cm rule
