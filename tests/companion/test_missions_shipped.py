"""The shipped mission set: every file valid, sized to the paper's tables and to a 3 m room."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.mission.reference import mission_reference
from companion.mission.schema import Mission, load_mission
from companion.mission.trajectories import Lissajous

MISSIONS = Path(__file__).resolve().parents[2] / "missions"
FILES = sorted(MISSIONS.glob("*.yaml"))
REQUIRED = {
    *(f"lissajous_{i}" for i in range(1, 6)),
    "polygon_mild",
    "polygon_agile",
    "screw_mild",
    "screw_agile",
    "zigzag",
    "lissajous_wind",
    "waypoint_step",
    "figure_eight",
    "gates",
    "hover",
    "default",
}
# The LMPC/NMPC paper (seed 004): Table III (Lissajous 1-5) and Table V, as (a_max m/s², v_max m/s).
TABLE_III = {1: (0.17, 0.49), 2: (0.37, 0.74), 3: (0.76, 1.05), 4: (1.48, 1.47), 5: (4.12, 2.45)}
TABLE_V = {
    "polygon_mild": (6.1, 0.5),
    "polygon_agile": (10.1, 1.1),
    "screw_mild": (0.35, 0.73),
    "screw_agile": (0.73, 1.05),
    "zigzag": (10.11, 0.47),
    "lissajous_wind": (0.37, 0.74),
}
ROOM_XY_M, ROOM_Z_M = 1.5, (0.1, 3.0)  # a 3 m x 3 m x 3 m room centred on (0, 0), floor at z = 0


def mission(name: str) -> Mission:
    return load_mission(MISSIONS / f"{name}.yaml", check_vehicle_model=False)


def test_the_whole_set_is_shipped() -> None:
    assert {f.stem for f in FILES} >= REQUIRED


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_every_file_is_valid_and_fits_the_room(path: Path) -> None:
    m = load_mission(path, check_vehicle_model=False)
    assert m.name == path.stem
    traj = m.trajectory_obj()
    s = traj.sample(traj.dense_times_s())
    assert np.all(np.abs(s.pos_enu_m[:, :2]) <= ROOM_XY_M)
    assert np.all((s.pos_enu_m[:, 2] >= ROOM_Z_M[0]) & (s.pos_enu_m[:, 2] <= ROOM_Z_M[1]))
    assert m.plant.get("airframe") == "default_quad"
    ref = mission_reference(m)
    assert ref.track_end_s - ref.track_start_s == pytest.approx(traj.duration_s)
    assert np.all(np.isfinite(ref.sample(ref.dense_times_s(0.05)).pos_enu_m))


def test_vehicle_models_named_by_the_missions_exist() -> None:
    """Fails until companion/vehicle_models/<name>.yaml is delivered for every model the set names."""
    missing = {m.vehicle_model for m in map(load_one, FILES) if not m.vehicle_model_path().is_file()}
    assert not missing, f"vehicle model files missing: {sorted(missing)}"


def load_one(path: Path) -> Mission:
    return load_mission(path, check_vehicle_model=False)


@pytest.mark.parametrize("level", sorted(TABLE_III))
def test_lissajous_match_table_iii(level: int) -> None:
    a_max, v_max = TABLE_III[level]
    m = mission(f"lissajous_{level}")
    traj = m.trajectory_obj()
    assert isinstance(traj, Lissajous)
    assert traj.max_acc_mps2() == pytest.approx(a_max, rel=0.03)
    assert traj.max_speed_mps() == pytest.approx(v_max, rel=0.03)
    assert (m.controller.type, m.controller.rate_hz, m.controller.horizon_steps) == ("lmpc", 40.0, 70)


def test_lissajous_set_is_one_family_scaled() -> None:
    """One shape up to a space and a time scale: normalised amplitudes, frequency ratios, phases agree."""
    trajs = [mission(f"lissajous_{i}").trajectory_obj() for i in TABLE_III]
    ref = trajs[0]
    for t in trajs[1:]:
        np.testing.assert_allclose(
            t.amplitude_m / t.amplitude_m[0], ref.amplitude_m / ref.amplitude_m[0], rtol=1e-3
        )
        np.testing.assert_allclose(
            t.omega_radps / t.omega_radps[0], ref.omega_radps / ref.omega_radps[0], rtol=1e-3
        )
        np.testing.assert_allclose(t.phase_rad, ref.phase_rad)
    speeds = [t.max_speed_mps() for t in trajs]
    assert speeds == sorted(speeds)


@pytest.mark.parametrize("name", sorted(TABLE_V))
def test_validation_trajectories_match_table_v(name: str) -> None:
    a_max, v_max = TABLE_V[name]
    traj = mission(name).trajectory_obj()
    assert traj.max_acc_mps2() == pytest.approx(a_max, rel=0.03)
    assert traj.max_speed_mps() == pytest.approx(v_max, rel=0.03)


def test_polygons_stop_two_seconds_at_each_vertex() -> None:
    for name in ("polygon_mild", "polygon_agile"):
        m = mission(name)
        assert m.trajectory.stop_s == 2.0 and m.trajectory.closed
        traj = m.trajectory_obj()
        t = np.linspace(0.0, traj.duration_s, 100_001)
        still = np.linalg.norm(traj.sample(t).vel_enu_mps, axis=1) < 1e-9
        n_vertices = len(m.trajectory.vertices)
        # Time at rest (the t = 0 instant aside) is one 2 s stop per vertex.
        assert still[1:].mean() * traj.duration_s == pytest.approx(2.0 * n_vertices, abs=0.01)


def test_zigzag_is_continuous() -> None:
    traj = mission("zigzag").trajectory_obj()
    t = np.linspace(0.1, traj.duration_s - 0.1, 50_001)
    assert np.linalg.norm(traj.sample(t).vel_enu_mps, axis=1).min() > 0.0


def test_wind_mission_is_lissajous_2_in_wind() -> None:
    windy, calm = mission("lissajous_wind"), mission("lissajous_2")
    assert windy.trajectory == calm.trajectory
    wind = np.asarray(windy.plant["wind"]["mean_ned_mps"], dtype=float)
    assert np.linalg.norm(wind) == pytest.approx(1.2, rel=0.05)
    assert "wind" not in calm.plant


def test_waypoint_step_is_time_critical_between_two_waypoints() -> None:
    m = mission("waypoint_step")
    assert m.time_critical and m.trajectory.type == "step"
    traj = m.trajectory_obj()
    points = np.unique(traj.sample(traj.dense_times_s()).pos_enu_m.round(9), axis=0)
    assert len(points) == 2 and np.linalg.norm(points[1] - points[0]) > 0.5


def test_figure_eight_is_paper_002_scaled() -> None:
    m = mission("figure_eight")
    cfg = m.trajectory
    size, omega = cfg.size_m, 2 * math.pi / cfg.period_s
    c = np.asarray(cfg.centre_enu_m)
    t = np.linspace(0.0, cfg.period_s, 300)
    u = omega * t  # paper 002: x = 4 sin t, y = 4 sin t cos t, z = 4 + 0.8 cos 2t, with 4 -> size
    expected = c + np.stack(
        [size * np.sin(u), size * np.sin(u) * np.cos(u), 0.2 * size * np.cos(2 * u)], axis=1
    )
    np.testing.assert_allclose(m.trajectory_obj().sample(t).pos_enu_m, expected, atol=1e-9)


def test_gates_mission_passes_every_gate() -> None:
    m = mission("gates")
    traj = m.trajectory_obj()
    pos = traj.sample(traj.dense_times_s(0.001)).pos_enu_m
    for gate in m.trajectory.gates:
        assert np.linalg.norm(pos - np.asarray(gate.centre_enu_m), axis=1).min() < 2e-3
    assert len(m.trajectory.gates) >= 4


def test_default_mission_is_short_lissajous_2() -> None:
    m = mission("default")
    assert m.trajectory == mission("lissajous_2").trajectory
    assert m.trajectory_obj().duration_s == pytest.approx(2 * math.pi / m.trajectory.omega_radps[0])
    total = mission_reference(m).duration_s
    assert 20.0 <= total <= 35.0
