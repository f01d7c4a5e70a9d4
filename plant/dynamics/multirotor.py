"""6-DOF multirotor: rigid body, rotors with first-order motors, body and rotor drag, wind, ground contact.

World NED, body FRD, ``q_frd_ned`` = ``[w, x, y, z]`` rotating FRD vectors into NED. The ground is the plane
``z_ned = 0`` and the centre of mass rests on it.

The continuous dynamics are written once in CasADi SX; one ``casadi.Function`` performs the RK4 substeps of a
10 ms block (motor command and wind held) including the ground contact, so a ``step()`` costs one native call.
Other durations run as single substeps, the last one shortened to fit (the substep length is an input).
The function takes the airframe as a parameter vector, so its C code depends only on the rotor count and the
block length: ``flightcore.codegen`` compiles it once with the system C compiler into a user cache directory and
loads it; without a compiler the same Function runs in CasADi's virtual machine (slower, same numbers).

Ground model (simple, honest): while the centre of mass is on the plane a normal force cancels any net
downward force (the vehicle lifts off only when thrust exceeds weight), Coulomb friction (smoothed near zero
speed) damps sliding, and the feet level the vehicle with a spring-damper torque proportional to the load
they carry. Reaching the plane from above zeroes the vertical velocity and records the touchdown speed.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flightcore import codegen
from flightcore.codegen import is_compiled  # noqa: F401  (re-exported: tests, bench)
from flightcore.frames import wxyz_from_euler_zyx
from plant.dynamics.airframe import GRAVITY_MPS2, Airframe
from plant.dynamics.wind import WindModel

BLOCK_S = 0.01  # the autopilot's period: one native call per block
MAX_PHYSICS_DT_S = 1.0 / 500.0

# Ground contact constants (not airframe properties: they describe feet on a hard floor).
GROUND_FRICTION_COEFF = 0.6
GROUND_FRICTION_SMOOTH_MPS = 0.05  # Coulomb friction is linear below this speed (keeps RK4 non-stiff)
GROUND_LEVEL_NATURAL_RADPS = 40.0  # feet spring: roll/pitch natural frequency at full weight
GROUND_LEVEL_DAMPING_RATIO = 1.0
GROUND_YAW_DAMPING_RADPS = 60.0  # yaw friction rate at full weight

_N_FIXED = 16  # parameter vector: fixed part (see _param_vector)
_DT_INDEX = 15  # the substep length, a parameter so that a short remainder substep needs no other code
_N_STATE_BASE = 13


def _n_params(n_rotors: int) -> int:
    return _N_FIXED + 4 * n_rotors + 3 * n_rotors


def _param_vector(af: Airframe, dt_s: float) -> np.ndarray:
    """Airframe (and substep) as the numeric parameter input of the step function."""
    fixed = [
        af.mass_kg,
        *af.inertia_kgm2,
        af.thrust_coeff_n_per_radps2,
        af.motor_tau_s,
        af.rotor_speed_min_radps,
        af.rotor_speed_max_radps,
        *af.drag_lin_n_per_mps,
        *af.drag_quad_n_per_mps2,
    ]
    fixed += [af.rotor_drag_coeff, dt_s]
    return np.concatenate(
        [np.asarray(fixed, dtype=float), af.allocation_matrix().ravel(), af.rotor_positions_frd_m.ravel()]
    )


@dataclass
class VehicleState:
    """Full plant state; every field a float numpy array."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    q_frd_ned: np.ndarray
    omega_frd_radps: np.ndarray
    rotor_speed_radps: np.ndarray

    def copy(self) -> VehicleState:
        return VehicleState(
            self.pos_ned_m.copy(),
            self.vel_ned_mps.copy(),
            self.q_frd_ned.copy(),
            self.omega_frd_radps.copy(),
            self.rotor_speed_radps.copy(),
        )


@dataclass
class _Symbols:
    """Unpacked symbolic parameters."""

    mass: ca.SX
    inertia: ca.SX
    k_f: ca.SX
    tau_m: ca.SX
    w_min: ca.SX
    w_max: ca.SX
    drag_lin: ca.SX
    drag_quad: ca.SX
    c_rd: ca.SX
    dt: ca.SX
    alloc: ca.SX  # (4, n)
    pos: ca.SX  # (3, n) columns are rotor positions
    n: int = 0


def _unpack(p: ca.SX, n: int) -> _Symbols:
    alloc = ca.reshape(p[_N_FIXED : _N_FIXED + 4 * n], n, 4).T  # row-major (4, n) from numpy ravel
    pos = ca.reshape(p[_N_FIXED + 4 * n : _N_FIXED + 7 * n], 3, n)  # row-major (n, 3) -> columns
    return _Symbols(
        mass=p[0],
        inertia=p[1:4],
        k_f=p[4],
        tau_m=p[5],
        w_min=p[6],
        w_max=p[7],
        drag_lin=p[8:11],
        drag_quad=p[11:14],
        c_rd=p[14],
        dt=p[_DT_INDEX],
        alloc=alloc,
        pos=pos,
        n=n,
    )


def _rot_body_to_ned(q: ca.SX) -> ca.SX:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _forces(s: _Symbols, xs: ca.SX, wind_ned: ca.SX) -> dict[str, ca.SX]:
    """Every force and moment at a state; the derivative and the logged outputs both come from here."""
    n = s.n
    vel, q, omega, w_rot = xs[3:6], xs[6:10], xs[10:13], xs[13 : 13 + n]
    rot = _rot_body_to_ned(q)
    thrust = s.k_f * w_rot * w_rot  # (n,), rotor speed never negative
    wrench = s.alloc @ thrust  # [T, Mx, My, Mz]
    airspeed_frd = rot.T @ (vel - wind_ned)
    drag_body = -(s.drag_lin + s.drag_quad * ca.fabs(airspeed_frd)) * airspeed_frd
    # Rotor (induced) drag: opposes the in-plane airspeed seen at each rotor, proportional to its speed.
    rotor_drag = ca.SX.zeros(3, 1)
    rotor_drag_moment = ca.SX.zeros(3, 1)
    for i in range(n):
        r_i = s.pos[:, i]
        v_i = airspeed_frd + ca.cross(omega, r_i)
        f_i = -s.c_rd * w_rot[i] * ca.vertcat(v_i[0], v_i[1], 0)
        rotor_drag += f_i
        rotor_drag_moment += ca.cross(r_i, f_i)
    drag_frd = drag_body + rotor_drag
    force_frd = ca.vertcat(0, 0, -wrench[0]) + drag_frd
    moment_frd = wrench[1:4] + rotor_drag_moment

    # Ground: normal force only when on (or below) the plane and the net force pushes into it.
    weight = s.mass * GRAVITY_MPS2
    force_ned = rot @ force_frd + ca.vertcat(0, 0, weight)
    on_plane = xs[2] >= 0
    normal = ca.if_else(on_plane, ca.fmax(force_ned[2], 0), 0)
    v_h = vel[0:2]
    friction = -GROUND_FRICTION_COEFF * normal * v_h / ca.sqrt(ca.sumsqr(v_h) + GROUND_FRICTION_SMOOTH_MPS**2)
    ground_ned = ca.vertcat(friction, -normal)
    load = ca.fmin(normal / weight, 2.0)
    down_in_body = rot[2, :].T  # world +z seen from the body
    tilt = ca.vertcat(-down_in_body[1], down_in_body[0], 0)  # e_z x down: zero when level
    wn = GROUND_LEVEL_NATURAL_RADPS
    k_lvl = s.inertia * wn**2
    d_lvl = s.inertia * 2 * GROUND_LEVEL_DAMPING_RATIO * wn
    d_rate = ca.vertcat(
        d_lvl[0] * omega[0], d_lvl[1] * omega[1], s.inertia[2] * GROUND_YAW_DAMPING_RADPS * omega[2]
    )
    ground_moment = load * (k_lvl * tilt - d_rate)
    return {
        "thrust": thrust,
        "drag_frd": drag_frd,
        "force_ned": force_ned + ground_ned,
        "nongrav_frd": force_frd + rot.T @ ground_ned,
        "moment_frd": moment_frd + ground_moment,
    }


def _derivative(s: _Symbols, xs: ca.SX, w_cmd: ca.SX, wind_ned: ca.SX) -> ca.SX:
    f = _forces(s, xs, wind_ned)
    vel, q, omega, w_rot = xs[3:6], xs[6:10], xs[10:13], xs[13:]
    acc = f["force_ned"] / s.mass
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    wx, wy, wz = omega[0], omega[1], omega[2]
    q_dot = 0.5 * ca.vertcat(
        -qx * wx - qy * wy - qz * wz,
        qw * wx + qy * wz - qz * wy,
        qw * wy + qz * wx - qx * wz,
        qw * wz + qx * wy - qy * wx,
    )
    j_omega = s.inertia * omega
    omega_dot = (f["moment_frd"] - ca.cross(omega, j_omega)) / s.inertia
    w_dot = (w_cmd - w_rot) / s.tau_m
    return ca.vertcat(vel, acc, q_dot, omega_dot, w_dot)


def _substep(s: _Symbols, xs: ca.SX, w_cmd: ca.SX, wind_ned: ca.SX, touchdown: ca.SX) -> tuple[ca.SX, ca.SX]:
    """One RK4 substep, then renormalise the quaternion and resolve contact with the plane."""
    h = s.dt
    k1 = _derivative(s, xs, w_cmd, wind_ned)
    k2 = _derivative(s, xs + 0.5 * h * k1, w_cmd, wind_ned)
    k3 = _derivative(s, xs + 0.5 * h * k2, w_cmd, wind_ned)
    k4 = _derivative(s, xs + h * k3, w_cmd, wind_ned)
    xn = xs + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    q = xn[6:10] / ca.norm_2(xn[6:10])
    below = xn[2] > 0
    impact = ca.logic_and(below, xn[5] > 0)
    touchdown = ca.if_else(impact, xn[5], touchdown)
    z = ca.if_else(below, 0, xn[2])
    vz = ca.if_else(below, ca.fmin(xn[5], 0), xn[5])
    return ca.vertcat(xn[0:2], z, xn[3:5], vz, q, xn[10:]), touchdown


def _function_name(n_rotors: int, n_substeps: int) -> str:
    return f"mr_step_n{n_rotors}_k{n_substeps}"


def build_step_function(n_rotors: int, n_substeps: int) -> ca.Function:
    """(x, motor_cmd, wind_ned, params) -> (x_next, aux) over ``n_substeps`` RK4 substeps.

    aux = [rotor thrust (n), drag FRD (3), specific force FRD (3), touchdown speed (1, -1 if none)],
    evaluated at the final state.
    """
    n = n_rotors
    x = ca.SX.sym("x", _N_STATE_BASE + n)
    u = ca.SX.sym("u", n)
    wind = ca.SX.sym("wind", 3)
    p = ca.SX.sym("p", _n_params(n))
    s = _unpack(p, n)
    u_c = ca.fmin(ca.fmax(u, 0), 1)
    w_cmd = ca.if_else(u_c > 0, ca.fmin(ca.fmax(u_c * s.w_max, s.w_min), s.w_max), 0)
    xs = x
    touchdown = ca.SX(-1.0)
    for _ in range(n_substeps):
        xs, touchdown = _substep(s, xs, w_cmd, wind, touchdown)
    f = _forces(s, xs, wind)
    aux = ca.vertcat(f["thrust"], f["drag_frd"], f["nongrav_frd"] / s.mass, touchdown)
    name = _function_name(n, n_substeps)
    return ca.Function(name, [x, u, wind, p], [xs, aux], ["x", "u", "wind_ned", "p"], ["x_next", "aux"])


def step_function(n_rotors: int, n_substeps: int, compiled: bool = True) -> ca.Function:
    """The (per-process cached) step function: native code when possible, else CasADi's VM."""
    return codegen.load_function(
        _function_name(n_rotors, n_substeps),
        lambda: build_step_function(n_rotors, n_substeps),
        sources=[__file__],
        extra=f"{GRAVITY_MPS2!r}|{n_rotors}|{n_substeps}",
        compiled=compiled,
    )


def _vec(value: object, size: int, name: str) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1) if np.ndim(value) else np.array([value], dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected {size} numbers, got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()}")
    return arr


class Multirotor:
    """The true vehicle: ``step()`` holds motor commands (0..1) and the wind over whole substeps."""

    def __init__(
        self,
        airframe: Airframe,
        wind: WindModel | None = None,
        pos_ned_m: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        physics_dt_s: float = 1.0 / 500.0,
        compiled: bool = True,
    ) -> None:
        if not (0.0 < physics_dt_s <= MAX_PHYSICS_DT_S * (1 + 1e-9)):
            raise ValueError(f"physics_dt_s: must be in (0, {MAX_PHYSICS_DT_S}] (500 Hz or faster)")
        self.airframe = airframe
        self.wind = wind
        self._n = airframe.n_rotors
        self._dt = float(physics_dt_s)
        self._block = max(1, int(np.floor(BLOCK_S / self._dt + 1e-9)))
        self._params = _param_vector(airframe, self._dt)
        self._x = np.zeros(_N_STATE_BASE + self._n)
        self._x_out = np.zeros_like(self._x)
        self._u = np.zeros(self._n)
        self._wind = np.zeros(3)
        self._aux = np.zeros(self._n + 7)
        # memoryviews of the same buffers: the per-block copy and reads cost a fraction of numpy's
        self._x_mv, self._x_out_mv, self._aux_mv = memoryview(self._x), memoryview(self._x_out), memoryview(self._aux)
        self._u_mv, self._u_pack = memoryview(self._u), struct.Struct(f"={self._n}d").pack_into
        self._compiled = compiled
        self._evals: dict[int, codegen.Bound] = {}
        self._eval_block: Callable[[], None] | None = None  # bound on the first full block
        self._time_ns = 0  # integer: a long run's clock never drifts off the autopilot's microseconds
        self._last_touchdown_mps = 0.0
        self._max_touchdown_mps = 0.0
        self.revision = 0  # moves on whenever the state changes (step, set_state): a reader's cached copy is stale
        pos = _vec(pos_ned_m, 3, "pos_ned_m")
        self.set_state(
            VehicleState(
                pos,
                np.zeros(3),
                wxyz_from_euler_zyx(0.0, 0.0, float(yaw_rad)),
                np.zeros(3),
                np.zeros(self._n),
            )
        )
        self._wind[:] = self._wind_at(0.0)
        # a constant wind (no gusts, no series) is read once, here, not per block (while it is still self.wind)
        self._constant_wind = wind if wind is not None and getattr(wind, "is_constant", False) else None

    # --- state ---------------------------------------------------------------------------------------------
    @property
    def state(self) -> VehicleState:
        """A copy of the state (read twice per 10 ms block): one copy of the vector, the fields views of it."""
        x = self._x.copy()
        return VehicleState(x[0:3], x[3:6], x[6:10], x[10:13], x[13 : 13 + self._n])

    def state_floats(self) -> list[float]:
        """The state as Python floats: pos, vel, q, omega, rotor speeds (``VehicleState``'s order; a new list)."""
        return self._x_mv.tolist()

    def set_state(self, state: VehicleState) -> None:
        """Replace the state (tests, resets); refreshes the logged forces for the new state."""
        pos = _vec(state.pos_ned_m, 3, "pos_ned_m")
        if pos[2] > 0.0:
            raise ValueError(f"pos_ned_m: z_ned = {pos[2]} m is below the ground plane z_ned = 0")
        q = _vec(state.q_frd_ned, 4, "q_frd_ned")
        norm = float(np.linalg.norm(q))
        if not 0.5 < norm < 1.5:
            raise ValueError(f"q_frd_ned: not a unit quaternion (norm {norm})")
        rotors = _vec(state.rotor_speed_radps, self._n, "rotor_speed_radps")
        if np.any(rotors < 0.0):
            raise ValueError("rotor_speed_radps: must be >= 0")
        self._x[0:3] = pos
        self._x[3:6] = _vec(state.vel_ned_mps, 3, "vel_ned_mps")
        self._x[6:10] = q / norm
        self._x[10:13] = _vec(state.omega_frd_radps, 3, "omega_frd_radps")
        self._x[13:] = rotors
        self.revision += 1
        self._refresh_outputs()

    @property
    def time_s(self) -> float:
        return self._time_ns * 1e-9

    @property
    def physics_dt_s(self) -> float:
        return self._dt

    @property
    def on_ground(self) -> bool:
        """Centre of mass on the ground plane (the contact model is active)."""
        return self._x_mv[2] >= 0.0  # a Python float: no numpy scalar

    # --- outputs for sensors and logs --------------------------------------------------------------------
    @property
    def specific_force_frd_mps2(self) -> np.ndarray:
        """Ideal accelerometer: non-gravitational force / mass in body FRD ([0, 0, -g] at rest or hover)."""
        return self._aux[self._n + 3 : self._n + 6].copy()

    def specific_force_floats(self) -> list[float]:
        """``specific_force_frd_mps2`` as Python floats (a new list)."""
        n = self._n
        return self._aux_mv[n + 3 : n + 6].tolist()

    @property
    def wind_ned_mps(self) -> np.ndarray:
        return self._wind.copy()

    @property
    def rotor_thrust_n(self) -> np.ndarray:
        return self._aux[: self._n].copy()

    @property
    def drag_frd_n(self) -> np.ndarray:
        """Body drag plus rotor drag, body FRD."""
        return self._aux[self._n : self._n + 3].copy()

    @property
    def last_touchdown_speed_mps(self) -> float:
        """Downward speed when the vehicle last reached the ground from the air (0 before any)."""
        return self._last_touchdown_mps

    @property
    def max_touchdown_speed_mps(self) -> float:
        return self._max_touchdown_mps

    # --- integration -------------------------------------------------------------------------------------
    def step(self, motor_cmd: np.ndarray, duration_s: float) -> None:
        """Advance ``duration_s`` holding ``motor_cmd`` (each in [0, 1]; clipped) and the wind.

        Whole 10 ms blocks run as one native call, the rest as single substeps; a remainder shorter than
        ``physics_dt_s`` (e.g. 5 ms to a 25 ms lockstep instant) is integrated as one shorter substep.
        """
        u = np.asarray(motor_cmd, dtype=float)
        if u.shape != (self._n,):
            raise ValueError(f"motor_cmd: expected {self._n} values, got shape {u.shape}")
        values = u.tolist()
        if not math.isfinite(sum(values)):  # NaN or inf anywhere makes the sum non-finite (floats: no ufunc)
            raise ValueError(f"motor_cmd: must be finite, got {values}")
        if not (duration_s >= 0.0 and math.isfinite(duration_s)):
            raise ValueError(f"duration_s: must be finite and >= 0, got {duration_s}")
        k = math.floor(duration_s / self._dt + 1e-6)
        remainder_s = duration_s - k * self._dt
        t0_s = self._time_ns * 1e-9  # time_s
        self._u_pack(self._u_mv, 0, *values)  # the floats straight into the input's memory
        done = 0
        while done < k:
            size = self._block if k - done >= self._block else 1
            self._advance(size, t0_s + done * self._dt)
            done += size
        if remainder_s > 1e-9:
            self._params[_DT_INDEX] = remainder_s
            try:
                self._advance(1, t0_s + done * self._dt)
            finally:
                self._params[_DT_INDEX] = self._dt
        self._time_ns += round(duration_s * 1e9)
        self.revision += 1

    def prepare(self) -> None:
        """Build (and compile, the first time on a machine) the step functions now, not mid-flight."""
        if self._eval_block is None:
            self._eval_block = self._evaluator(self._block)
        self._evaluator(1)

    def _advance(self, n_substeps: int, t_s: float) -> None:
        wind = self.wind
        if wind is not None and wind is not self._constant_wind:
            self._wind[:] = wind.velocity_ned_mps(t_s)
        if n_substeps == self._block:
            if self._eval_block is None:
                self._eval_block = self._evaluator(self._block)
            self._eval_block()
        else:
            self._evaluator(n_substeps)()
        if not math.isfinite(sum(self._x_out_mv.tolist())):
            raise FloatingPointError(f"physics diverged at t = {t_s:.3f} s (state {self._x_out})")
        self._x_mv[:] = self._x_out_mv
        touchdown = self._aux_mv[-1]  # a Python float
        if touchdown >= 0.0:
            self._last_touchdown_mps = float(touchdown)
            self._max_touchdown_mps = max(self._max_touchdown_mps, float(touchdown))

    def _evaluator(self, n_substeps: int) -> Callable[[], None]:
        """Zero-copy evaluator of the step function bound to this vehicle's arrays (built on first use).

        Zero substeps (outputs at a state set from outside) always run in CasADi's VM: not worth compiling.
        """
        if n_substeps not in self._evals:
            fun = step_function(self._n, n_substeps, self._compiled and n_substeps > 0)
            self._evals[n_substeps] = codegen.Bound(
                fun, [self._x, self._u, self._wind, self._params], [self._x_out, self._aux]
            )
        return self._evals[n_substeps].eval

    def _wind_at(self, t_s: float) -> np.ndarray:
        return self.wind.velocity_ned_mps(t_s) if self.wind is not None else np.zeros(3)

    def _refresh_outputs(self) -> None:
        """Evaluate the logged forces at the current state without advancing (zero substeps)."""
        self._evaluator(0)()
        self._aux[-1] = -1.0
