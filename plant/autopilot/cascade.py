"""The position loop feeding the attitude cascade in one native call (hold, takeoff, land, offboard position).

Run one after the other from Python, the two loops cost two input fills, two calls and the hand-over of the
attitude setpoint through arrays. Here the same two CasADi functions are composed symbolically (the position
loop's attitude and thrust outputs become the attitude cascade's setpoint inputs) and compiled as one, bound to
the two controllers' own buffers: each controller fills its inputs and finishes its step as it does alone
(checks, counters, state), so results are those of the separate calls bit for bit
(tests/plant/test_plant_cascade.py), and either controller alone still works as before.
"""

from __future__ import annotations

import struct

import casadi as ca
import numpy as np

from flightcore import codegen
from plant.autopilot import attitude_control, mixer, position_control, quat
from plant.autopilot.attitude_control import AttitudeController, AttitudeOutput
from plant.autopilot.position_control import PositionController, PositionOutput

# One input vector: the position loop's (pos_sp, vel_sp, pos, vel, its 5-entry tail) then the attitude cascade's
# from q on (q, omega, rate_sp, thrust, dt, landed, mode); its q_sp and thrust come from the position loop.
_N_POS_U = 17
_ATT_THRUST = 14  # in the attitude input: q_sp (0..3), q (4..7), omega (8..10), rate_sp (11..13), thrust, ...


def _function_name(n_rotors: int) -> str:
    return f"plant_position_attitude_{n_rotors}"


def build_cascade_function(n_rotors: int) -> ca.Function:
    """(u, pos state, pos p, att state, att p, mixer p) -> (pos out, pos state next, att out, att state next)."""
    pos = position_control.build_step_function()
    att = attitude_control.build_step_function(n_rotors)
    n_att = att.nnz_in(0)
    u = ca.SX.sym("u", _N_POS_U + n_att - 4)
    x_p, p_p = ca.SX.sym("state_pos", pos.nnz_in(1)), ca.SX.sym("p_pos", pos.nnz_in(2))
    x_a, p_a, pm = (ca.SX.sym(name, att.nnz_in(i + 1)) for i, name in enumerate(("state_att", "p_att", "pm")))
    out_p, next_p = pos(u[0:_N_POS_U], x_p, p_p)
    att_rest = u[_N_POS_U:]  # the attitude input from index 4 on
    u_att = ca.vertcat(out_p[0:4], att_rest[0 : _ATT_THRUST - 4], out_p[4], att_rest[_ATT_THRUST - 3 :])
    out_a, next_a = att(u_att, x_a, p_a, pm)
    return ca.Function(_function_name(n_rotors), [u, x_p, p_p, x_a, p_a, pm], [out_p, next_p, out_a, next_a],
                       ["u", "state_pos", "p_pos", "state_att", "p_att", "pm"],
                       ["out_pos", "state_pos_next", "out_att", "state_att_next"])


def cascade_function(n_rotors: int) -> ca.Function:
    """The compiled composition for ``n_rotors`` (CasADi VM without a compiler)."""
    return codegen.load_function(
        _function_name(n_rotors),
        lambda: build_cascade_function(n_rotors),
        sources=[__file__, position_control.__file__, attitude_control.__file__, mixer.__file__, quat.__file__],
        extra=f"{n_rotors}|{position_control.GRAVITY_MPS2!r}",
    )


class PositionAttitudeCascade:
    """``position.update`` then ``attitude.update`` with the position loop's setpoint, as one native call."""

    def __init__(self, position: PositionController, attitude: AttitudeController) -> None:
        self.position = position
        self.attitude = attitude
        _, x_p, p_p, out_p, next_p = position.buffers
        _, x_a, p_a, pm, out_a, next_a = attitude.buffers
        self._fn = codegen.Bound(cascade_function(attitude.mixer.n_rotors), [None, x_p, p_p, x_a, p_a, pm],
                                 [out_p, next_p, out_a, next_a])
        self._u = self._fn.args[0]
        # the flight stack's case writes its Python floats straight into the input's memory (half the cost of
        # ``u[:] = list``)
        self._u_mv, self._u_pack = memoryview(self._u), struct.Struct(f"={self._u.size}d").pack_into

    def update(
        self,
        pos_sp_ned_m: np.ndarray,
        vel_sp_ned_mps: np.ndarray,
        yaw_sp_rad: float,
        pos_ned_m: np.ndarray,
        vel_ned_mps: np.ndarray,
        q_frd_ned: np.ndarray,
        omega_frd_radps: np.ndarray,
        dt_s: float,
        landed: bool = False,
        vel_max_up_mps: float | None = None,
    ) -> tuple[PositionOutput, AttitudeOutput]:
        """One step of both loops (arguments as theirs). A ValueError from the position loop (infinite
        setpoint) leaves both controllers' state as it was, as the separate calls do."""
        position, attitude, u = self.position, self.attitude, self._u
        nd, f64, s3 = np.ndarray, _F64, _SHAPE3
        if (type(pos_sp_ned_m) is nd and type(vel_sp_ned_mps) is nd and type(pos_ned_m) is nd
                and type(vel_ned_mps) is nd and type(q_frd_ned) is nd and type(omega_frd_radps) is nd
                and pos_sp_ned_m.dtype is f64 and vel_sp_ned_mps.dtype is f64 and pos_ned_m.dtype is f64
                and vel_ned_mps.dtype is f64 and q_frd_ned.dtype is f64 and omega_frd_radps.dtype is f64
                and pos_sp_ned_m.shape == s3 and vel_sp_ned_mps.shape == s3 and pos_ned_m.shape == s3
                and vel_ned_mps.shape == s3 and q_frd_ned.shape == (4,) and omega_frd_radps.shape == s3):
            # the flight stack's case (float64 vectors, checked inline: no call per vector): one write of every
            # Python float into the input (thrust 0.0: the loop's is used)
            self._u_pack(self._u_mv, 0, *pos_sp_ned_m.tolist(), *vel_sp_ned_mps.tolist(), *pos_ned_m.tolist(),
                         *vel_ned_mps.tolist(), *position.tail(yaw_sp_rad, dt_s, landed, vel_max_up_mps),
                         *q_frd_ned.tolist(), *omega_frd_radps.tolist(), *attitude.tail(0.0, dt_s, landed))
        elif (_plain(pos_sp_ned_m, 3) and _plain(vel_sp_ned_mps, 3) and _plain(pos_ned_m, 3)
                and _plain(vel_ned_mps, 3) and _plain(q_frd_ned, 4) and _plain(omega_frd_radps, 3)):
            # other float arrays (e.g. float32): the same numbers through numpy's conversion
            u[:] = [*pos_sp_ned_m.tolist(), *vel_sp_ned_mps.tolist(), *pos_ned_m.tolist(), *vel_ned_mps.tolist(),
                    *position.tail(yaw_sp_rad, dt_s, landed, vel_max_up_mps), *q_frd_ned.tolist(),
                    *omega_frd_radps.tolist(), *attitude.tail(0.0, dt_s, landed)]
        else:  # each controller's own checks (and errors naming the field), then their inputs copied over
            position.fill(pos_sp_ned_m, vel_sp_ned_mps, yaw_sp_rad, pos_ned_m, vel_ned_mps, dt_s, landed,
                          vel_max_up_mps)
            attitude.fill(_IDENTITY, 0.0, q_frd_ned, omega_frd_radps, dt_s, landed)
            u[:_N_POS_U], u[_N_POS_U:] = position.buffers[0], attitude.buffers[0][4:]
        self._fn.eval()
        pos_out = self.position.finish()
        return pos_out, self.attitude.finish()

    def update_floats(
        self,
        setpoint: list[float],
        yaw_sp_rad: float,
        state: list[float],
        dt_s: float,
        landed: bool = False,
        vel_max_up_mps: float | None = None,
    ) -> tuple[PositionOutput, AttitudeOutput]:
        """``update`` for a caller that already holds the vectors as checked Python floats (the flight stack):
        ``setpoint`` = pos_sp + vel_sp (6, NaN = not set), ``state`` = pos, vel, q, omega (13, finite)."""
        position, attitude = self.position, self.attitude
        self._u_pack(self._u_mv, 0, *setpoint, *state[0:6], *position.tail(yaw_sp_rad, dt_s, landed, vel_max_up_mps),
                     *state[6:13], *attitude.tail(0.0, dt_s, landed))
        self._fn.eval()
        pos_out = position.finish()
        return pos_out, attitude.finish()


_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_F64 = np.dtype(np.float64)
_SHAPE3 = (3,)


def _plain(v: object, n: int) -> bool:
    """A float array of ``n``: straight into the input buffer."""
    return type(v) is np.ndarray and v.shape == (n,) and v.dtype.kind == "f"
