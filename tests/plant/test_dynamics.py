"""Plant 6-DOF dynamics: hover, free fall, thrust and speed limits, ground contact, frames, wind, robustness.

Expected values come from the airframe's coefficients and first principles worked out here, never from the
simulator itself.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.constants import g as G
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve

from flightcore.frames import (
    euler_zyx_from_wxyz,
    quat_flu_enu_to_frd_ned,
    quat_frd_ned_to_flu_enu,
    wxyz_from_euler_zyx,
    wxyz_to_rotation,
)
from plant.dynamics.airframe import Airframe, load_airframe
from plant.dynamics.multirotor import Multirotor, VehicleState, is_compiled, step_function
from plant.dynamics.wind import WindConfig, WindModel

DT = 0.01  # the autopilot's call period


@pytest.fixture(scope="module")
def af() -> Airframe:
    return load_airframe("default_quad")


def without_drag(af: Airframe) -> Airframe:
    data = af.model_dump()
    data.update(drag_lin_n_per_mps=(0, 0, 0), drag_quad_n_per_mps2=(0, 0, 0), rotor_drag_coeff=0.0)
    return Airframe.model_validate(data)


def hover_speed_radps(af: Airframe) -> float:
    """Rotor speed at which n rotors of k_f carry the weight."""
    return float(np.sqrt(af.mass_kg * G / (af.n_rotors * af.thrust_coeff_n_per_radps2)))


def airborne(af: Airframe, rotor_radps: float | np.ndarray, z_ned_m: float = -20.0, **kw) -> Multirotor:
    mr = Multirotor(af, pos_ned_m=(0.0, 0.0, z_ned_m), **kw)
    st = mr.state
    st.rotor_speed_radps = np.broadcast_to(np.asarray(rotor_radps, dtype=float), (af.n_rotors,)).copy()
    mr.set_state(st)
    return mr


def hold_attitude(mr: Multirotor, q_frd_ned: np.ndarray) -> None:
    """An ideal attitude loop: attitude pinned, body rates zero, everything else free."""
    st = mr.state
    st.q_frd_ned = np.asarray(q_frd_ned, dtype=float)
    st.omega_frd_radps = np.zeros(3)
    mr.set_state(st)


def body_drag_frd(af: Airframe, airspeed_frd_mps: np.ndarray, rotor_radps: np.ndarray) -> np.ndarray:
    """The drag model written out independently: body linear + quadratic, rotor drag in the rotor plane."""
    v = np.asarray(airspeed_frd_mps, dtype=float)
    drag = -(np.asarray(af.drag_lin_n_per_mps) + np.asarray(af.drag_quad_n_per_mps2) * np.abs(v)) * v
    drag[:2] -= af.rotor_drag_coeff * float(np.sum(rotor_radps)) * v[:2]
    return drag


# --- hover and the thrust map ---------------------------------------------------------------------------


def test_hover_holds_altitude(af: Airframe) -> None:
    w_hover = hover_speed_radps(af)
    mr = airborne(af, w_hover)
    u = np.full(4, w_hover / af.rotor_speed_max_radps)
    for _ in range(500):
        mr.step(u, DT)
    st = mr.state
    assert mr.time_s == pytest.approx(5.0)
    assert np.max(np.abs(st.pos_ned_m - [0.0, 0.0, -20.0])) < 1e-6
    assert np.max(np.abs(st.vel_ned_mps)) < 1e-6
    assert np.max(np.abs(st.omega_frd_radps)) < 1e-9
    assert mr.specific_force_frd_mps2 == pytest.approx([0.0, 0.0, -G], abs=1e-6)
    assert mr.rotor_thrust_n == pytest.approx(np.full(4, af.mass_kg * G / 4), rel=1e-9)
    assert not mr.on_ground


def test_hover_thrust_norm_and_linear_thrust_map(af: Airframe) -> None:
    max_thrust = af.n_rotors * af.thrust_coeff_n_per_radps2 * af.rotor_speed_max_radps**2
    assert af.max_thrust_n == pytest.approx(max_thrust)
    assert af.hover_thrust_norm == pytest.approx(af.mass_kg * G / max_thrust)
    assert 0.55 < af.hover_thrust_norm < 0.65
    # The mixer's linear thrust map: motor command sqrt(u_norm) gives collective thrust u_norm * T_max.
    for u_norm in (0.3, af.hover_thrust_norm, 0.9):
        mr = airborne(af, 0.0)
        for _ in range(30):  # 12 motor time constants
            mr.step(np.full(4, np.sqrt(u_norm)), DT)
        assert float(np.sum(mr.rotor_thrust_n)) == pytest.approx(u_norm * max_thrust, rel=1e-4)
    mr = airborne(af, np.sqrt(af.hover_thrust_norm) * af.rotor_speed_max_radps)
    for _ in range(300):
        mr.step(np.full(4, np.sqrt(af.hover_thrust_norm)), DT)
    assert abs(mr.state.pos_ned_m[2] + 20.0) < 1e-6


def test_motor_lag_is_first_order(af: Airframe) -> None:
    mr = airborne(af, 0.0)
    mr.step(np.full(4, 0.8), 0.02)
    target = 0.8 * af.rotor_speed_max_radps
    expected = target * (1.0 - np.exp(-0.02 / af.motor_tau_s))
    assert mr.state.rotor_speed_radps == pytest.approx(np.full(4, expected), rel=1e-4)
    # A running motor never idles below rotor_speed_min; zero stops it.
    mr.step(np.full(4, 1e-4), 0.5)
    assert mr.state.rotor_speed_radps == pytest.approx(np.full(4, af.rotor_speed_min_radps), rel=1e-6)
    mr.step(np.zeros(4), 0.5)
    assert np.max(mr.state.rotor_speed_radps) < 1e-3 * af.rotor_speed_min_radps


# --- free fall, full thrust, top speed ----------------------------------------------------------------


def test_free_fall_follows_half_g_t_squared(af: Airframe) -> None:
    mr = airborne(without_drag(af), 0.0, z_ned_m=-50.0)
    for k in range(1, 101):
        mr.step(np.zeros(4), DT)
        t = k * DT
        assert mr.state.pos_ned_m[2] == pytest.approx(-50.0 + 0.5 * G * t * t, abs=1e-9)
    assert mr.state.vel_ned_mps == pytest.approx([0.0, 0.0, G * 1.0], abs=1e-9)
    assert mr.specific_force_frd_mps2 == pytest.approx(np.zeros(3), abs=1e-12)


def test_falling_accelerometer_reads_drag_over_mass(af: Airframe) -> None:
    mr = airborne(af, 0.0, z_ned_m=-50.0)
    for _ in range(50):
        mr.step(np.zeros(4), DT)
    vel = mr.state.vel_ned_mps
    assert 3.0 < vel[2] < 0.5 * G  # slower than in vacuum
    drag = body_drag_frd(af, vel, np.zeros(4))  # level, so FRD = NED
    assert mr.drag_frd_n == pytest.approx(drag, rel=1e-9)
    assert mr.specific_force_frd_mps2 == pytest.approx(drag / af.mass_kg, rel=1e-9)


def test_full_thrust_vertical_acceleration(af: Airframe) -> None:
    mr = airborne(af, af.rotor_speed_max_radps)
    mr.step(np.ones(4), DT)
    climb_acc = -mr.state.vel_ned_mps[2] / DT
    expected = af.n_rotors * af.thrust_coeff_n_per_radps2 * af.rotor_speed_max_radps**2 / af.mass_kg - G
    assert climb_acc == pytest.approx(expected, rel=2e-3)  # drag below 0.07 m/s is negligible
    assert climb_acc == pytest.approx(6.4, abs=0.1)  # the paper's quadrotor


def terminal_level_flight(af: Airframe) -> tuple[float, float]:
    """Force balance at full thrust, level flight north at speed V with pitch theta (nose down < 0)."""
    thrust = af.max_thrust_n
    rotors = np.full(af.n_rotors, af.rotor_speed_max_radps)

    def residual(z: np.ndarray) -> list[float]:
        speed, theta = z
        c, s = np.cos(theta), np.sin(theta)
        rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        force = rot @ (np.array([0.0, 0.0, -thrust]) + body_drag_frd(af, rot.T @ [speed, 0, 0], rotors))
        force[2] += af.mass_kg * G
        return [force[0], force[2]]

    speed, theta = fsolve(residual, [10.0, -0.8], xtol=1e-12)
    assert np.max(np.abs(residual(np.array([speed, theta])))) < 1e-8
    return float(speed), float(theta)


def test_top_speed_at_full_thrust_holding_altitude(af: Airframe) -> None:
    speed, theta = terminal_level_flight(af)
    assert speed == pytest.approx(10.0, abs=0.5)  # the paper's quadrotor
    q = wxyz_from_euler_zyx(0.0, theta, 0.0)
    mr = airborne(af, af.rotor_speed_max_radps, z_ned_m=-100.0)
    for _ in range(3000):
        hold_attitude(mr, q)
        mr.step(np.ones(4), DT)
    vel = mr.state.vel_ned_mps
    assert vel[0] == pytest.approx(speed, rel=2e-3)
    assert abs(vel[1]) < 1e-9
    assert abs(vel[2]) < 0.02


# --- ground contact ------------------------------------------------------------------------------------


@pytest.mark.parametrize("u", [0.0, 0.3, 0.7])
def test_sitting_on_ground_stays_at_zero(af: Airframe, u: float) -> None:
    """Zero, idle-ish and just-below-weight thrust (u^2 = 0.49 < hover 0.605)."""
    mr = Multirotor(af)
    assert mr.on_ground
    for _ in range(200):
        mr.step(np.full(4, u), DT)
        z = mr.state.pos_ned_m[2]
        assert z == 0.0
    st = mr.state
    assert mr.on_ground
    assert np.max(np.abs(st.vel_ned_mps)) < 1e-12
    assert mr.specific_force_frd_mps2 == pytest.approx([0.0, 0.0, -G], abs=1e-9)
    assert np.max(np.abs(euler_zyx_from_wxyz(st.q_frd_ned))) < 1e-9
    assert mr.last_touchdown_speed_mps == 0.0


def test_lifts_off_only_above_weight(af: Airframe) -> None:
    for ratio, lifts in ((0.98, False), (1.05, True)):
        mr = Multirotor(af)
        u = np.full(4, np.sqrt(ratio * af.hover_thrust_norm))
        for _ in range(100):
            mr.step(u, DT)
        z = mr.state.pos_ned_m[2]
        if lifts:
            assert not mr.on_ground
            # After spin-up the net upward acceleration is 0.05 g (less a little drag).
            assert -0.5 * 0.05 * G * 1.0**2 < z < -0.5 * 0.05 * G * 0.8**2
        else:
            assert mr.on_ground and z == 0.0


def drop_touchdown_speed(af: Airframe, height_m: float) -> float:
    """1-D fall with the vertical drag law, integrated independently."""

    def rhs(_t: float, y: np.ndarray) -> list[float]:
        v = y[1]
        drag = af.drag_lin_n_per_mps[2] * v + af.drag_quad_n_per_mps2[2] * v * abs(v)
        return [v, G - drag / af.mass_kg]

    def hit(_t: float, y: np.ndarray) -> float:
        return y[0]

    hit.terminal = True
    sol = solve_ivp(rhs, (0.0, 10.0), [-height_m, 0.0], events=hit, rtol=1e-10, atol=1e-12)
    return float(sol.y_events[0][0][1])


@pytest.mark.parametrize("with_drag", [False, True])
def test_drop_records_touchdown_speed(af: Airframe, with_drag: bool) -> None:
    frame = af if with_drag else without_drag(af)
    mr = airborne(frame, 0.0, z_ned_m=-1.0)
    lowest = -1.0
    for _ in range(100):
        mr.step(np.zeros(4), DT)
        lowest = max(lowest, mr.state.pos_ned_m[2])
    expected = drop_touchdown_speed(frame, 1.0) if with_drag else np.sqrt(2 * G * 1.0)
    # Contact is resolved at the end of a 2 ms substep: at most g * dt late.
    assert mr.last_touchdown_speed_mps == pytest.approx(expected, abs=G * mr.physics_dt_s)
    assert mr.max_touchdown_speed_mps == mr.last_touchdown_speed_mps
    assert lowest == 0.0  # never below the ground
    st = mr.state
    assert mr.on_ground and st.pos_ned_m[2] == 0.0 and abs(st.vel_ned_mps[2]) < 1e-12
    if not with_drag:
        assert np.sqrt(2 * G) * 0.99 < mr.last_touchdown_speed_mps < np.sqrt(2 * G) * 1.01


def test_ground_levels_a_tilted_vehicle_and_stops_sliding(af: Airframe) -> None:
    mr = Multirotor(af)
    st = mr.state
    st.q_frd_ned = wxyz_from_euler_zyx(0.3, -0.2, 1.0)
    st.vel_ned_mps = np.array([1.0, -0.5, 0.0])
    st.omega_frd_radps = np.array([2.0, -1.0, 3.0])
    mr.set_state(st)
    for _ in range(100):
        mr.step(np.zeros(4), DT)
        assert mr.state.pos_ned_m[2] == 0.0
    st = mr.state
    roll, pitch, _yaw = euler_zyx_from_wxyz(st.q_frd_ned)
    assert abs(roll) < 1e-3 and abs(pitch) < 1e-3
    assert np.max(np.abs(st.omega_frd_radps)) < 1e-3
    assert np.hypot(*st.vel_ned_mps[:2]) < 1e-3
    # Coulomb friction stops 1.12 m/s within v^2 / (2 mu g) ~ 0.1 m (plus the smoothed tail).
    assert np.hypot(*st.pos_ned_m[:2]) < 0.2


def test_differential_thrust_on_ground_stays_level_ish(af: Airframe) -> None:
    """An attitude loop winding up on the ground: right motors (1, 4) at 0.55, left (2, 3) idle."""
    mr = Multirotor(af)
    for _ in range(300):
        mr.step(np.array([0.55, 0.05, 0.05, 0.55]), DT)
        assert mr.state.pos_ned_m[2] == 0.0
    roll, pitch, _ = euler_zyx_from_wxyz(mr.state.q_frd_ned)
    assert roll < 0.0  # the lifted right side rolls it left, resisted by the feet
    assert abs(roll) < 0.05 and abs(pitch) < 1e-6
    assert np.max(np.abs(mr.state.omega_frd_radps)) < 1e-3


# --- frames and signs ----------------------------------------------------------------------------------


def initial_acc_ned(mr: Multirotor, u: np.ndarray) -> np.ndarray:
    v0 = mr.state.vel_ned_mps
    mr.step(u, 0.002)
    return (mr.state.vel_ned_mps - v0) / 0.002


@pytest.mark.parametrize(
    ("roll", "pitch", "yaw", "direction"),
    [
        (0.0, -0.2, 0.0, (1.0, 0.0)),  # nose down -> north
        (0.0, 0.2, 0.0, (-1.0, 0.0)),  # nose up -> south
        (0.2, 0.0, 0.0, (0.0, 1.0)),  # right wing down -> east
        (0.0, -0.2, np.pi / 2, (0.0, 1.0)),  # facing east, nose down -> east
    ],
)
def test_tilt_points_thrust_the_right_way(af: Airframe, roll, pitch, yaw, direction) -> None:
    frame = without_drag(af)
    w_hover = hover_speed_radps(frame)
    mr = airborne(frame, w_hover)
    hold_attitude(mr, wxyz_from_euler_zyx(roll, pitch, yaw))
    acc = initial_acc_ned(mr, np.full(4, w_hover / frame.rotor_speed_max_radps))
    tilt = abs(roll) + abs(pitch)
    assert acc[:2] == pytest.approx(G * np.sin(tilt) * np.array(direction), abs=1e-6)
    assert acc[2] == pytest.approx(G * (1.0 - np.cos(tilt)), abs=1e-6)


def test_attitude_matches_scipy_rotation_and_frames_round_trip(af: Airframe) -> None:
    frame = without_drag(af)
    w_hover = hover_speed_radps(frame)
    mr = airborne(frame, w_hover)
    q = wxyz_from_euler_zyx(0.3, -0.25, 2.0)
    hold_attitude(mr, q)
    acc = initial_acc_ned(mr, np.full(4, w_hover / frame.rotor_speed_max_radps))
    expected = wxyz_to_rotation(q).apply([0.0, 0.0, -G]) + np.array([0.0, 0.0, G])
    assert acc == pytest.approx(expected, abs=1e-6)
    q_sim = mr.state.q_frd_ned
    assert euler_zyx_from_wxyz(q_sim) == pytest.approx([0.3, -0.25, 2.0], abs=1e-9)
    assert quat_flu_enu_to_frd_ned(quat_frd_ned_to_flu_enu(q_sim)) == pytest.approx(q_sim, abs=1e-12)
    yawed = Multirotor(af, yaw_rad=0.7)
    assert euler_zyx_from_wxyz(yawed.state.q_frd_ned) == pytest.approx([0.0, 0.0, 0.7], abs=1e-12)


def test_yaw_torque_follows_spin_convention(af: Airframe) -> None:
    """spin +1 rotors (CCW from above) speeding up yaw the body nose-right (+z FRD)."""
    w_hi, w_lo = 850.0, 700.0
    rotors = np.array([w_hi if r.spin == 1 else w_lo for r in af.rotors])
    mr = airborne(without_drag(af), rotors)
    u = rotors / af.rotor_speed_max_radps
    w0 = mr.state.omega_frd_radps
    mr.step(u, 0.002)
    yaw_acc = (mr.state.omega_frd_radps[2] - w0[2]) / 0.002
    expected = af.torque_coeff_nm_per_radps2 * 2 * (w_hi**2 - w_lo**2) / af.inertia_kgm2[2]
    assert yaw_acc == pytest.approx(expected, rel=1e-3)
    assert yaw_acc > 0.0
    assert abs(mr.state.omega_frd_radps[0]) < 1e-9 and abs(mr.state.omega_frd_radps[1]) < 1e-9


def test_roll_and_pitch_torque_signs(af: Airframe) -> None:
    frame = without_drag(af)
    w_hover = hover_speed_radps(frame)
    left = np.array([r.position_frd_m[1] < 0 for r in frame.rotors])
    front = np.array([r.position_frd_m[0] > 0 for r in frame.rotors])
    for mask, axis in ((left, 0), (front, 1)):
        rotors = np.where(mask, 1.1 * w_hover, w_hover)
        mr = airborne(frame, rotors)
        mr.step(rotors / frame.rotor_speed_max_radps, 0.01)
        omega = mr.state.omega_frd_radps
        # Left rotors up -> roll right (+x); front rotors up -> pitch nose up (+y).
        assert omega[axis] > 0.0 and abs(omega[1 - axis]) < 1e-9


def test_torque_free_tumble_conserves_momentum_and_energy(af: Airframe) -> None:
    """Rotors stopped, no drag: Euler's equations keep |J omega| and omega.J omega (gyroscopic term)."""
    frame = without_drag(af)
    mr = airborne(frame, 0.0, z_ned_m=-1000.0)
    st = mr.state
    st.omega_frd_radps = np.array([0.5, 3.0, 2.0])
    mr.set_state(st)
    inertia = np.asarray(frame.inertia_kgm2)
    omega0 = mr.state.omega_frd_radps
    # The first substep's omega_x change is (Iyy - Izz) wy wz / Ixx * dt to first order.
    mr.step(np.zeros(4), 0.002)
    omega1 = mr.state.omega_frd_radps
    expected_dx = (inertia[1] - inertia[2]) * omega0[1] * omega0[2] / inertia[0] * 0.002
    assert omega1[0] - omega0[0] == pytest.approx(expected_dx, rel=0.05)
    for _ in range(200):
        mr.step(np.zeros(4), DT)
    omega = mr.state.omega_frd_radps
    assert np.max(np.abs(omega - omega0)) > 0.1  # it really precesses
    momentum_ned = wxyz_to_rotation(mr.state.q_frd_ned).apply(inertia * omega)
    momentum0_ned = inertia * omega0  # started level
    assert momentum_ned == pytest.approx(momentum0_ned, rel=1e-6, abs=1e-9)
    assert omega @ (inertia * omega) == pytest.approx(omega0 @ (inertia * omega0), rel=1e-7)
    assert np.linalg.norm(mr.state.q_frd_ned) == pytest.approx(1.0, abs=1e-12)


# --- wind ---------------------------------------------------------------------------------------------


def test_constant_wind_pushes_hover_downwind(af: Airframe) -> None:
    wind_ned = np.array([5.0, 0.0, 0.0])
    wind = WindModel(WindConfig(mean_ned_mps=tuple(wind_ned)), seed=1)
    w_hover = hover_speed_radps(af)
    mr = airborne(af, w_hover, wind=wind)
    assert mr.wind_ned_mps == pytest.approx(wind_ned)
    u = np.full(4, w_hover / af.rotor_speed_max_radps)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    acc = initial_acc_ned(mr, u)
    expected_drag = body_drag_frd(af, -wind_ned, np.full(4, w_hover))
    assert expected_drag[0] > 0.0
    # The airspeed falls by ~0.2 % over the 2 ms substep, so the mean drag is that much lower.
    assert acc == pytest.approx(expected_drag / af.mass_kg, rel=3e-3, abs=1e-6)
    for _ in range(1500):
        hold_attitude(mr, level)
        mr.step(u, DT)
    vel = mr.state.vel_ned_mps
    assert vel[0] == pytest.approx(5.0, abs=0.05)  # drifts at the wind's speed
    assert mr.state.pos_ned_m[0] > 50.0
    assert np.linalg.norm(mr.drag_frd_n) < 0.1 * np.linalg.norm(expected_drag)


# --- other airframes, backends, bad input -----------------------------------------------------------------


def test_hexarotor_hovers_and_stays_balanced() -> None:
    hexa = load_airframe("hexa_x")
    assert hexa.n_rotors == 6
    w_hover = hover_speed_radps(hexa)
    mr = airborne(hexa, w_hover, compiled=False)  # CasADi VM: no compile for a one-off rotor count
    for _ in range(200):
        mr.step(np.full(6, w_hover / hexa.rotor_speed_max_radps), DT)
    assert abs(mr.state.pos_ned_m[2] + 20.0) < 1e-6
    assert np.max(np.abs(mr.state.omega_frd_radps)) < 1e-9  # geometry and spins balance


def test_compiled_and_virtual_machine_agree(af: Airframe) -> None:
    fun = step_function(af.n_rotors, 5)
    if not is_compiled(fun):
        pytest.skip("no C compiler here: only the CasADi VM backend exists")
    rng = np.random.default_rng(3)
    wind = WindConfig(mean_ned_mps=(2.0, -1.0, 0.3))
    w_hover = hover_speed_radps(af)
    a = airborne(af, w_hover, wind=WindModel(wind, 0), compiled=True)
    b = airborne(af, w_hover, wind=WindModel(wind, 0), compiled=False)
    u_hover = w_hover / af.rotor_speed_max_radps
    for _ in range(300):
        u = u_hover + 0.05 * rng.standard_normal() + 0.002 * rng.standard_normal(4)
        a.step(u, DT)
        b.step(u, DT)
    sa, sb = a.state, b.state
    assert np.linalg.norm(sa.pos_ned_m - [0.0, 0.0, -20.0]) > 1.0  # it flew
    assert np.linalg.norm(sa.omega_frd_radps) > 1e-3  # and turned
    for name in ("pos_ned_m", "vel_ned_mps", "q_frd_ned", "omega_frd_radps", "rotor_speed_radps"):
        assert getattr(sa, name) == pytest.approx(getattr(sb, name), rel=1e-9, abs=1e-9), name


def test_odd_durations_use_single_substeps(af: Airframe) -> None:
    w_hover = hover_speed_radps(af)
    u = np.full(4, 0.9)
    a, b = airborne(af, w_hover), airborne(af, w_hover)
    a.step(u, 0.05)
    for _ in range(25):
        b.step(u, 0.002)
    assert a.time_s == pytest.approx(0.05) and b.time_s == pytest.approx(0.05)
    assert a.state.pos_ned_m == pytest.approx(b.state.pos_ned_m, abs=1e-12)
    a.step(u, 0.0)
    assert a.time_s == pytest.approx(0.05)


def test_remainder_shorter_than_a_substep(af: Airframe) -> None:
    """A 25 ms lockstep period against a 10 ms autopilot gives 5 ms steps: 2 substeps and a 1 ms one."""
    w_hover = hover_speed_radps(af)
    u = np.array([0.9, 0.85, 0.8, 0.95])
    coarse = airborne(af, w_hover)
    fine = airborne(af, w_hover, physics_dt_s=0.001, compiled=False)
    for _ in range(40):
        coarse.step(u, 0.005)
        fine.step(u, 0.005)
    assert coarse.time_s == pytest.approx(0.2, abs=1e-12)
    a, b = coarse.state, fine.state
    assert np.linalg.norm(a.omega_frd_radps) > 1.0  # the uneven rotors spun it up
    assert a.omega_frd_radps == pytest.approx(b.omega_frd_radps, rel=1e-6)
    assert a.pos_ned_m == pytest.approx(b.pos_ned_m, abs=1e-8)


def test_bad_input_is_rejected_clearly(af: Airframe) -> None:
    mr = Multirotor(af)
    with pytest.raises(ValueError, match="motor_cmd"):
        mr.step(np.array([0.5, np.nan, 0.5, 0.5]), DT)
    with pytest.raises(ValueError, match="motor_cmd"):
        mr.step(np.ones(3), DT)
    with pytest.raises(ValueError, match="duration_s"):
        mr.step(np.ones(4), -0.01)
    with pytest.raises(ValueError, match="duration_s"):
        mr.step(np.ones(4), float("nan"))
    with pytest.raises(ValueError, match="pos_ned_m"):
        Multirotor(af, pos_ned_m=(0.0, 0.0, 0.5))
    with pytest.raises(ValueError, match="physics_dt_s"):
        Multirotor(af, physics_dt_s=0.01)
    bad = mr.state
    bad.q_frd_ned = np.array([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="q_frd_ned"):
        mr.set_state(bad)
    bad = mr.state
    bad.omega_frd_radps = np.array([0.0, np.inf, 0.0])
    with pytest.raises(ValueError, match="omega_frd_radps"):
        mr.set_state(bad)
    # Out-of-range commands saturate instead of failing (an autopilot may overshoot 1.0 by rounding).
    mr.step(np.full(4, 1.5), 0.2)
    assert mr.state.rotor_speed_radps == pytest.approx(
        np.full(4, af.rotor_speed_max_radps * (1 - np.exp(-0.2 / af.motor_tau_s))), rel=1e-4
    )
    assert isinstance(mr.state, VehicleState)
