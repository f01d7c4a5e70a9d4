"""Eq. 1 of the LMPC/NMPC paper as CasADi SX functions, built from the same ``VehicleModel`` parameters.

The numeric reference is ``vehicle_model.dynamics_enu``; this module exists because optimisers (NMPC) and the
EKF need exact Jacobians and a discrete step that CasADi can differentiate, and tests pin both to the numeric
model. Frames and layout as there: world ENU, body FLU, Z-Y-X Euler angles.

Vectors (``companion.model.state_layout``): x = [p_enu_m(3), v_enu_mps(3), roll, pitch, yaw] (9, ``MODEL_STATE``),
u = [roll_cmd, pitch_cmd, yaw_cmd (rad), thrust_n] (4, ``MODEL_INPUT``), d = disturbance force ENU in N (3), held
constant over a step.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from companion.model.state_layout import MODEL_INPUT, MODEL_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel

DIST_DIM = 3


def _symbols() -> tuple[ca.SX, ca.SX, ca.SX]:
    return ca.SX.sym("x", MODEL_STATE.size), ca.SX.sym("u", MODEL_INPUT.size), ca.SX.sym("d", DIST_DIM)


def _body_z_enu(roll: ca.SX, pitch: ca.SX, yaw: ca.SX) -> ca.SX:
    """Third column of ``frames.matrix_from_euler_zyx``: where the thrust points (the only column eq. 1 uses)."""
    cr, sr = ca.cos(roll), ca.sin(roll)
    cp, sp = ca.cos(pitch), ca.sin(pitch)
    cy, sy = ca.cos(yaw), ca.sin(yaw)
    return ca.vertcat(cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr)


def dynamics_expr(model: VehicleModel, x: ca.SX, u: ca.SX, d: ca.SX) -> ca.SX:
    """Eq. 1 as an SX expression of given symbols (for callers composing larger graphs, e.g. NMPC)."""
    vel = x[MODEL_STATE.vel]
    att = x[MODEL_STATE.att]
    drag = ca.DM(model.drag.tolist())
    gain = ca.DM(model.gain.tolist())
    tau = ca.DM(model.tau_s.tolist())
    acc = (_body_z_enu(att[0], att[1], att[2]) * u[MODEL_INPUT.thrust] - drag * vel + d) / model.mass_kg
    acc = acc - ca.DM([0.0, 0.0, GRAVITY_MPS2])
    att_dot = (gain * u[MODEL_INPUT.att_cmd] - att) / tau
    return ca.vertcat(vel, acc, att_dot)


def symbolic_dynamics(model: VehicleModel) -> ca.Function:
    """Continuous dynamics ``f(x[9], u[4], d[3]) -> x_dot[9]``."""
    x, u, d = _symbols()
    return ca.Function("f", [x, u, d], [dynamics_expr(model, x, u, d)], ["x", "u", "d"], ["x_dot"])


def rk4_expr(
    model: VehicleModel, x: ca.SX, u: ca.SX, d: ca.SX, dt: ca.SX | float, substeps: int = 1
) -> ca.SX:
    """Classic RK4 of eq. 1 over ``dt`` seconds in ``substeps`` equal steps, input and disturbance held."""
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = dynamics_expr(model, xk, u, d)
        k2 = dynamics_expr(model, xk + 0.5 * h * k1, u, d)
        k3 = dynamics_expr(model, xk + 0.5 * h * k2, u, d)
        k4 = dynamics_expr(model, xk + h * k3, u, d)
        xk = xk + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return xk


def _check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not (dt > 0.0 and dt < 10.0):
        raise ValueError(f"dt_s must be a finite step in (0, 10) s, got {dt_s!r}")
    return dt


def rk4_step(model: VehicleModel, dt_s: float, substeps: int = 1) -> ca.Function:
    """Discrete step ``F(x, u, d) -> x_next`` over a fixed ``dt_s`` (the NMPC's shooting interval)."""
    dt = _check_dt(dt_s)
    x, u, d = _symbols()
    x_next = rk4_expr(model, x, u, d, dt, substeps)
    return ca.Function("F", [x, u, d], [x_next], ["x", "u", "d"], ["x_next"])


def rk4_step_variable_dt(model: VehicleModel, substeps: int = 1) -> ca.Function:
    """Discrete step ``F(x, u, d, dt) -> x_next`` for irregular sample times (the EKF)."""
    x, u, d = _symbols()
    dt = ca.SX.sym("dt")
    x_next = rk4_expr(model, x, u, d, dt, substeps)
    return ca.Function("F_dt", [x, u, d, dt], [x_next], ["x", "u", "d", "dt"], ["x_next"])


def dynamics_jacobians(model: VehicleModel) -> ca.Function:
    """Continuous Jacobians ``(x, u, d) -> (A = df/dx [9x9], B = df/du [9x4], E = df/dd [9x3])``."""
    x, u, d = _symbols()
    f = dynamics_expr(model, x, u, d)
    return ca.Function(
        "f_jac",
        [x, u, d],
        [ca.jacobian(f, x), ca.jacobian(f, u), ca.jacobian(f, d)],
        ["x", "u", "d"],
        ["A", "B", "E"],
    )


def rk4_jacobians(model: VehicleModel, dt_s: float | None = None, substeps: int = 1) -> ca.Function:
    """Discrete step with its exact Jacobians: ``(x, u, d[, dt]) -> (x_next, A, B, E)``.

    A = dx_next/dx (9x9), B = dx_next/du (9x4), E = dx_next/dd (9x3). With ``dt_s=None`` the step length is a
    fourth input (irregular steps, as the EKF needs); otherwise it is fixed (the NMPC's linearisation).
    """
    x, u, d = _symbols()
    if dt_s is None:
        dt = ca.SX.sym("dt")
        inputs, names = [x, u, d, dt], ["x", "u", "d", "dt"]
    else:
        dt = _check_dt(dt_s)
        inputs, names = [x, u, d], ["x", "u", "d"]
    x_next = rk4_expr(model, x, u, d, dt, substeps)
    return ca.Function(
        "F_jac",
        inputs,
        [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, u), ca.jacobian(x_next, d)],
        names,
        ["x_next", "A", "B", "E"],
    )


class NumericFunction:
    """Fast repeated numeric evaluation of a CasADi function with dense float outputs.

    A plain ``casadi.Function`` call converts every numpy argument to a DM and back (~100x the cost of the
    arithmetic for these small models); CasADi's buffer API evaluates in place into preallocated arrays. The
    returned arrays are reused by the next call: copy what must outlive it.
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        for i in range(fn.n_out()):
            if fn.nnz_out(i) != fn.numel_out(i):
                raise ValueError(f"{fn.name()}: output {fn.name_out(i)} must be dense (see dense())")
        # Flat C-contiguous storage (what the buffer API accepts), column-major like CasADi.
        self._args = [np.zeros(fn.numel_in(i)) for i in range(fn.n_in())]
        self._flat_outs = [np.zeros(fn.numel_out(i)) for i in range(fn.n_out())]
        self._outs = tuple(
            o.reshape(fn.size_out(i), order="F") if fn.size2_out(i) > 1 else o
            for i, o in enumerate(self._flat_outs)
        )
        self._buffer = None
        if hasattr(fn, "buffer"):
            self._buffer, self._eval = fn.buffer()
            for i, a in enumerate(self._args):
                self._buffer.set_arg(i, memoryview(a))
            for i, o in enumerate(self._flat_outs):
                self._buffer.set_res(i, memoryview(o))

    def __call__(self, *args: np.ndarray | float) -> tuple[np.ndarray, ...]:
        """Outputs: vectors (n x 1) as 1-D arrays, matrices 2-D; views into reused storage."""
        if len(args) != len(self._args):
            raise ValueError(f"{self.fn.name()} takes {len(self._args)} arguments, got {len(args)}")
        for i, (buf, value) in enumerate(zip(self._args, args, strict=True)):
            flat = np.ravel(np.asarray(value, dtype=float).T)  # column-major, like CasADi
            if flat.size != buf.size:
                name = f"{self.fn.name()}: {self.fn.name_in(i)}"
                raise ValueError(f"{name} needs {buf.size} values, got {flat.size}")
            buf[:] = flat
        if self._buffer is not None:
            self._eval()
        else:  # casadi without the buffer API: same results, slower
            for out, res in zip(self._flat_outs, self.fn(*self._args), strict=True):
                out[:] = np.ravel(res.full().T)
        return self._outs


def dense(fn: ca.Function) -> ca.Function:
    """The same function with every output densified (for ``NumericFunction``)."""
    sx_in = fn.sx_in()
    outs = [ca.densify(o) for o in fn.call(sx_in)]
    return ca.Function(fn.name(), sx_in, outs, fn.name_in(), fn.name_out())
