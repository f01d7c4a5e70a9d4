"""Nonlinear MPC of the paper (section II-D, eq. 10-14, Algorithm 2): RTI-SQP on CasADi + OSQP.

State xi_N = [p_enu(3), v_enu(3), roll, pitch] and input u_N = [roll_cmd, pitch_cmd, thrust_n] in the world
frame (Euler angles at the horizon's yaw); the prediction is eq. 1 by RK4 with the EKF disturbance held
(``nmpc_model``). Yaw is commanded outside the optimiser as for the LMPC (``yaw.YawCommander``) and held at
that command over the horizon (where a reduced-attitude autopilot such as PX4's points the thrust). Cost,
weights, terminal P, limits and OSQP settings are the LMPC's (``cfg``); the vehicle's true tilt
cos(roll) cos(pitch) >= cos(max_tilt) bounds the predicted attitude, the disc the commands are checked against
bounds the commands (as its inscribed 16-gon), and the thrust is the thrust along body z, so eq. 9 has nothing
to do here. ``nmpc_qp`` has the QP.

Per solve (Algorithm 2): time-shift the last solution (primal and dual) by the reference time elapsed,
linearise the horizon around it (one native CasADi call), assemble ONE sparse QP with the pattern fixed at
start-up, solve it with OSQP warm-started, step. Further SQP iterations run while ``max_sqp_iterations``,
the solve budget (``cfg.solve_budget_s``) and the KKT threshold allow; the first solve after a reset has no
previous solution and iterates up to ``cold_iterations`` from the reference trim's inputs flown from the
measured state, time ignored (the paper's t_k = 0). ``warm_start`` seeds the guess from another controller's
heading-free plan (LMPC -> NMPC switch).

``predicted_inputs`` are in the form every controller fills (heading-free attitude commands and the vertical
thrust component, eq. 3 / eq. 9 inverted at the predicted attitude), so the fallback chain replays them.

``report_kkt`` (off by default) adds the NLP's KKT residual at the new guess to ``info``: one more
linearisation and QP assembly per step (~20 % of an RTI step at N = 30) for a diagnostic nothing in flight
reads; the SQP loop's own KKT test (``max_sqp_iterations`` > 1) does not depend on it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from companion.control.commands import clip_tilt, compensate_thrust
from companion.control.linear_model import IU_ATT as IU_ATT_HF
from companion.control.linear_model import IX_ATT as IX_ATT_HF
from companion.control.linear_model import HoverLinearModel, TrimWorkspace
from companion.control.mpc_common import check_reference, check_vector, terminal_cost
from companion.control.nmpc_model import IU_ATT, IU_THRUST, IX_ATT, NU, NX, PredictionModel
from companion.control.nmpc_qp import RtiQp
from companion.control.types import ControlOutput, MpcConfig, PlanReplay, ReferenceWindow
from companion.control.yaw import YawCommander, hf_from_world, world_from_hf
from companion.model.vehicle_model import VehicleModel


def reheading(roll_rad: float, pitch_rad: float, yaw_from_rad: float, yaw_to_rad: float) -> tuple[float, float]:
    """World Euler roll/pitch at ``yaw_to`` that point the body z axis where (roll, pitch) did at ``yaw_from``.

    Hands the measured tilt to the horizon's (commanded) yaw without changing the thrust direction.
    """
    cr, sr, cp, sp = math.cos(roll_rad), math.sin(roll_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    bx, by, bz = sp * cr, -sr, cp * cr  # body z in the frame of yaw_from
    dy = yaw_from_rad - yaw_to_rad
    c, s = math.cos(dy), math.sin(dy)
    hx, hy = c * bx - s * by, s * bx + c * by  # ... and in the frame of yaw_to
    return math.asin(max(-1.0, min(1.0, -hy))), math.atan2(hx, bz)


@dataclass
class _Guess:
    """A solution (or the seed of one) in world Euler angles at ``yaw_rad``, for the horizon starting at ``t0_s``."""

    states: np.ndarray  # (N + 1, 8)
    inputs: np.ndarray  # (N, 3)
    yaw_rad: float
    t0_s: float
    duals: np.ndarray


class NonlinearMpc(PlanReplay):
    """The paper's NMPC (Controller protocol). ``x0`` ENU [p, v, roll, pitch, yaw], ``dist_enu_n`` in N."""

    name = "nmpc"

    def __init__(
        self,
        model: VehicleModel,
        cfg: MpcConfig | None = None,
        *,
        max_sqp_iterations: int = 1,
        cold_iterations: int = 10,
        kkt_tol: float = 1e-3,
        report_kkt: bool = False,
        substeps: int = 1,
        compiled: bool = True,
    ) -> None:
        self.model = model
        self.cfg = cfg if cfg is not None else MpcConfig(rate_hz=20.0, horizon_steps=30)
        for name, value in (("max_sqp_iterations", max_sqp_iterations), ("cold_iterations", cold_iterations)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")
        if not (np.isfinite(kkt_tol) and kkt_tol >= 0.0):
            raise ValueError(f"kkt_tol: must be finite and >= 0, got {kkt_tol!r}")
        self.max_sqp_iterations = int(max_sqp_iterations)
        self.cold_iterations = int(cold_iterations)
        self.kkt_tol = float(kkt_tol)
        self.report_kkt = bool(report_kkt)
        self.dt_s = self.cfg.dt_s
        self.horizon_steps = n = self.cfg.horizon_steps
        self.limits = self.cfg.limits(model)
        self.lin = HoverLinearModel.build(model, self.dt_s)  # for the trim and the LMPC's terminal cost
        self._trim = TrimWorkspace(model, n + 1)  # the reference's trim, in place every tick
        self._hover_va = np.zeros((n + 1, 3))  # "position" mode: the velocity and acceleration of hover
        self._a_att = np.diag(self.lin.a[IX_ATT_HF, IX_ATT_HF]).copy()  # attitude_command_for's first-order step
        self._inv_b_att = 1.0 / np.diag(self.lin.b[IX_ATT_HF, IU_ATT_HF])
        self._ref_tmp = np.empty((2, n + 1))
        w = self.cfg.weights
        self.p_term = p_term = terminal_cost(self.lin, w)  # the LMPC's
        self.prediction = PredictionModel(model, self.dt_s, n, substeps, compiled)
        pm = self.prediction
        self._qp = RtiQp(n, self.limits, w.q_diag, w.r_diag, p_term, pm.a_pattern, pm.b_pattern)
        self._setup_qp()
        self._yaw = YawCommander(self.cfg.yaw_rate_max_radps, self.dt_s)
        self._grid_s = self.dt_s * np.arange(n + 1)
        self._guess: _Guess | None = None
        self._pending: tuple[np.ndarray | None, np.ndarray] | None = None
        self._plan: np.ndarray | None = None
        self._plan_tick = 0
        self._tick = 0
        self.solution: tuple[np.ndarray, np.ndarray] | None = None  # last (states, inputs), world, for tests/logs

    def _setup_qp(self) -> None:
        """OSQP set up on the hover problem, so its scaling sees the values flight will bring."""
        n = self.horizon_steps
        xi_ref, u_ref = self.reference(ReferenceWindow.hover(np.zeros(3), n, self.dt_s), np.zeros(3), 0.0)
        xi_next, a_nz, b_nz = self.prediction.linearise(xi_ref, u_ref, np.zeros(3), 0.0)
        qp = self._qp
        qp.assemble(xi_ref[0], xi_ref, u_ref, xi_next, a_nz, b_nz, xi_ref, u_ref, 0.0, qp.bounds(xi_ref[0]), qp.y)
        self._qp.setup(self.cfg.osqp_kwargs())

    # --- Controller protocol -------------------------------------------------------------------------

    def reset(self) -> None:
        self._qp.reset()
        self._yaw.reset()
        self._guess = None
        self._pending = None
        self._plan = None
        self.solution = None

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        self._tick += 1  # a tick elapses even when the input is rejected, so shifted plans stay aligned
        x0 = check_vector("x0", x0, 9)
        dist = check_vector("dist_enu_n", dist_enu_n, 3)
        check_reference(ref, self.horizon_steps, self.dt_s, self._grid_s)  # the LMPC's grid contract
        t_start = time.perf_counter()
        yaw_ref = None if ref.yaw_rad is None else float(ref.yaw_rad[0])
        yaw = self._yaw.update(float(x0[8]), yaw_ref)
        roll, pitch = reheading(float(x0[6]), float(x0[7]), float(x0[8]), yaw)
        xi0 = np.array([*x0[:6], roll, pitch])
        xi_ref, u_ref = self.reference(ref, dist, yaw)
        guess, source = self._prepare_guess(xi0, dist, yaw, float(ref.t_s[0]), xi_ref, u_ref)
        states, inputs, y = guess.states, guess.inputs, guess.duals
        cold = source == "reference"
        budget = math.inf if cold else self.cfg.solve_budget_s
        max_it = self.cold_iterations if cold else self.max_sqp_iterations
        qp, pm = self._qp, self.prediction
        bounds = qp.bounds(xi0)
        status, qp_iters, sqp_iters, kkt, step = "solved", 0, 0, math.nan, math.nan
        assembled_at_final = False
        for it in range(max_it):
            t_it = time.perf_counter()
            xi_next, a_nz, b_nz = pm.linearise(states, inputs, dist, yaw)
            if not (np.all(np.isfinite(xi_next)) and np.all(np.isfinite(a_nz)) and np.all(np.isfinite(b_nz))):
                status = "error"
                break
            qp.assemble(xi0, states, inputs, xi_next, a_nz, b_nz, xi_ref, u_ref, yaw, bounds, y)
            assembled_at_final = True
            if it > 0:
                kkt = qp.kkt_residual(y)
                if kkt <= self.kkt_tol:
                    break
            z, y_new, status, iters = qp.solve(y)
            qp_iters += iters
            sqp_iters += 1
            if not np.all(np.isfinite(z)):
                z = np.full_like(z, np.nan)
            step = float(np.max(np.abs(z - qp.dev)))
            states = xi_ref + z[: qp.nxs].reshape(-1, NX)  # the QP's variables are deviations from the reference
            inputs = u_ref + z[qp.nxs :].reshape(-1, NU)
            if status not in self.cfg.accepted_statuses or not np.isfinite(step):
                assembled_at_final = False  # reported, but never kept as the next guess
                break
            y = y_new
            assembled_at_final = False
            now = time.perf_counter()
            if (now - t_start) + (now - t_it) > budget:  # another iteration like this one would overrun
                break
        accepted = status in self.cfg.accepted_statuses
        if accepted and self.report_kkt and not assembled_at_final:
            xi_next, a_nz, b_nz = pm.linearise(states, inputs, dist, yaw)
            qp.assemble(xi0, states, inputs, xi_next, a_nz, b_nz, xi_ref, u_ref, yaw, bounds, y)
            kkt = qp.kkt_residual(y)
        if accepted:
            self._guess = _Guess(states, inputs, yaw, float(ref.t_s[0]), y)
        elif status == "error":
            self._guess = None  # the guess itself is broken: start again from the reference
        elif source == "warm_start":
            self._guess = guess  # a failed QP keeps the seed (the next solve shifts it); a shifted guess stays too
        out = self._output(states, inputs, yaw)
        out.status = status
        out.solver_iterations = qp_iters
        out.solve_time_s = time.perf_counter() - t_start
        out.info = {
            "sqp_iterations": sqp_iters,
            "kkt_residual": kkt,
            "guess": source,
            "step_inf_norm": step,
            "compiled": pm.compiled,
        }
        if accepted and out.is_finite:
            self._plan = out.predicted_inputs
            self._plan_tick = self._tick
            self.solution = (states, inputs)
        return out

    # --- pieces, public for tests, the app and the benchmark ------------------------------------------

    def reference(self, ref: ReferenceWindow, dist_enu_n: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(xi_ref (N+1, 8), u_ref (N, 3)) in world Euler angles at ``yaw_rad``: eq. 1's exact trim.

        The same trim as the LMPC's (``HoverLinearModel.exact_trim``, compensating d), with the thrust along
        body z instead of its vertical part; in "position" mode velocity and acceleration are hover's.
        """
        n = self.horizon_steps
        xi_ref = np.empty((n + 1, NX))
        xi_ref[:, 0:3] = ref.pos_enu_m[: n + 1]
        if self.cfg.reference_mode == "full":
            vel, acc = ref.vel_enu_mps[: n + 1], ref.acc_enu_mps2[: n + 1]
        else:
            vel = acc = self._hover_va
        xi_ref[:, 3:6] = vel
        trim = self._trim
        trim.solve(vel, acc, np.asarray(dist_enu_n, dtype=float), yaw_rad)  # HoverLinearModel.exact_trim in place
        att_hf = trim.att_hf
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)  # world_from_hf, elementwise into xi_ref
        roll, pitch, tmp = xi_ref[:, 6], xi_ref[:, 7], self._ref_tmp
        np.multiply(att_hf[:, 0], c, out=roll)
        roll += np.multiply(att_hf[:, 1], s, out=tmp[0])
        np.multiply(att_hf[:, 0], -s, out=pitch)
        pitch += np.multiply(att_hf[:, 1], c, out=tmp[0])
        cos_tilt = np.multiply(np.cos(roll, out=tmp[0]), np.cos(pitch, out=tmp[1]), out=tmp[0])
        thrust = np.divide(trim.fz, cos_tilt, out=tmp[0])
        u_ref = np.empty((n, NU))
        # HoverLinearModel.attitude_command_for, in place: (next - a now) / b
        u_att = np.multiply(xi_ref[:-1, IX_ATT], self._a_att, out=u_ref[:, IU_ATT])
        np.subtract(xi_ref[1:, IX_ATT], u_att, out=u_att)
        u_att *= self._inv_b_att
        u_ref[:, IU_THRUST] = thrust[:-1]
        return xi_ref, u_ref

    def warm_start(
        self,
        states: np.ndarray | None,
        inputs: np.ndarray,
        dt_s: float | None = None,
        yaw_cmd_rad: float | None = None,
    ) -> None:
        """Seed the next solve's guess with another controller's plan (e.g. the LMPC's, at a switch).

        ``inputs`` (M, 3) heading-free [roll_cmd_hf, pitch_cmd_hf, thrust_z_n] (``ControlOutput.predicted_inputs``,
        or ``LinearMpc.shifted_plan()``), its first row for the next solve; ``states`` (M + 1, 8)
        [p, v, roll_hf, pitch_hf] or None (then the inputs are rolled out through eq. 1 from the measured
        state). ``dt_s`` is the plan's step (default this controller's): the plan is resampled onto this
        horizon (inputs held, states interpolated, the last values held past the plan's end).
        ``yaw_cmd_rad``: the yaw the other controller commanded last; the yaw command continues from (and holds)
        it instead of restarting at the measured yaw, so the switch does not step the yaw either.
        """
        src_dt = self.dt_s if dt_s is None else float(dt_s)
        if not (np.isfinite(src_dt) and src_dt > 0.0):
            raise ValueError(f"dt_s: must be finite and > 0, got {dt_s!r}")
        u = np.asarray(inputs, dtype=float)
        if u.ndim != 2 or u.shape[1] != NU or u.shape[0] < 1:
            raise ValueError(f"inputs: expected shape (M >= 1, 3), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("inputs: contains non-finite values")
        n = self.horizon_steps
        idx = np.minimum(np.floor(self._grid_s[:-1] / src_dt + 1e-9).astype(int), u.shape[0] - 1)
        u_res = u[idx].copy()
        x_res = None
        if states is not None:
            x = np.asarray(states, dtype=float)
            if x.shape != (u.shape[0] + 1, NX):
                raise ValueError(f"states: expected shape ({u.shape[0] + 1}, {NX}) for {len(u)} inputs, got {x.shape}")
            if not np.all(np.isfinite(x)):
                raise ValueError("states: contains non-finite values")
            t_src = src_dt * np.arange(x.shape[0])
            x_res = np.column_stack([np.interp(self._grid_s, t_src, x[:, i]) for i in range(NX)])
        assert u_res.shape == (n, NU)
        if yaw_cmd_rad is not None:
            if not np.isfinite(yaw_cmd_rad):
                raise ValueError(f"yaw_cmd_rad: must be finite, got {yaw_cmd_rad!r}")
            self._yaw.reset()
            self._yaw.update(float(yaw_cmd_rad))  # starts (and holds) the command there
        self._pending = (x_res, u_res)

    def guess_from_plan(
        self, states_hf: np.ndarray | None, inputs_hf: np.ndarray, xi0: np.ndarray, dist: np.ndarray, yaw: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """A heading-free plan on this horizon's grid as the world-frame guess (states (N+1, 8), inputs (N, 3)).

        The inverse of the ``predicted_inputs`` form: eq. 3 at ``yaw``, eq. 9 at the plan's attitude (the given
        states, or eq. 1 rolled out from ``xi0`` when there are none); the first state is ``xi0``.
        """
        n = self.horizon_steps
        inputs = np.array(inputs_hf, dtype=float)
        inputs[:, 0], inputs[:, 1] = world_from_hf(inputs_hf[:, 0], inputs_hf[:, 1], yaw)
        rollout = states_hf is None
        if rollout:
            states = np.empty((n + 1, NX))
        else:
            states = np.array(states_hf, dtype=float)
            states[:, 6], states[:, 7] = world_from_hf(states_hf[:, 6], states_hf[:, 7], yaw)
        states[0] = xi0
        for k in range(n):
            inputs[k, 2] = compensate_thrust(inputs_hf[k, 2], states[k, 6], states[k, 7], self.limits.max_tilt_rad)
            if rollout:
                states[k + 1] = self.prediction.step(states[k], inputs[k], dist, yaw)
        return states, inputs


    # --- internals ---------------------------------------------------------------------------------------

    def _prepare_guess(
        self, xi0: np.ndarray, dist: np.ndarray, yaw: float, t0_s: float, xi_ref: np.ndarray, u_ref: np.ndarray
    ) -> tuple[_Guess, str]:
        """Algorithm 2 step 1: the initial guess, its first state the measured one."""
        n = self.horizon_steps
        zero_duals = np.zeros(self._qp.m)
        if self._pending is not None:
            x_hf, u_hf = self._pending
            self._pending = None
            states, inputs = self.guess_from_plan(x_hf, u_hf, xi0, dist, yaw)
            return _Guess(states, inputs, yaw, t0_s, zero_duals), "warm_start"
        g = self._guess
        shift = None if g is None else round((t0_s - g.t0_s) / self.dt_s)
        if g is None or shift is None or shift < 0 or shift >= n:  # the reference trim's inputs, flown from xi0
            states = self.prediction.rollout(xi0, u_ref, dist, yaw)
            return _Guess(states, u_ref.copy(), yaw, t0_s, zero_duals), "reference"
        inputs = np.concatenate([g.inputs[shift:], np.repeat(g.inputs[-1:], shift, axis=0)])
        tail = [g.states[-1]]
        for _ in range(shift):  # extend the horizon with the last input held
            tail.append(self.prediction.step(tail[-1], g.inputs[-1], dist, g.yaw_rad))
        states = np.concatenate([g.states[shift:], np.array(tail[1:]).reshape(-1, NX)])
        if yaw != g.yaw_rad:  # same heading-free tilt, new heading (eq. 3 both ways)
            for arr, sl in ((states, IX_ATT), (inputs, IU_ATT)):
                roll_hf, pitch_hf = hf_from_world(arr[:, sl.start], arr[:, sl.start + 1], g.yaw_rad)
                arr[:, sl.start], arr[:, sl.start + 1] = world_from_hf(roll_hf, pitch_hf, yaw)
        states[0] = xi0
        return _Guess(states, inputs, yaw, t0_s, self._qp.shift_duals(g.duals, shift)), "shifted"

    def _output(self, states: np.ndarray, inputs: np.ndarray, yaw: float) -> ControlOutput:
        """The first input as the command on the wire and the plan in the heading-free, vertical-thrust form."""
        lim = self.limits
        u0 = inputs[0]
        roll_cmd, pitch_cmd = clip_tilt(float(u0[0]), float(u0[1]), lim.max_tilt_rad)
        thrust = float(u0[IU_THRUST])
        if np.isfinite(thrust):
            thrust = float(np.clip(thrust, lim.min_thrust_n, lim.max_thrust_n))
        thrust_norm = self.model.thrust_n_to_norm(thrust) if np.isfinite(thrust) else math.nan
        plan = np.empty_like(inputs)
        plan[:, 0], plan[:, 1] = hf_from_world(inputs[:, 0], inputs[:, 1], yaw)
        plan[:, 2] = inputs[:, IU_THRUST] * np.cos(states[:-1, 6]) * np.cos(states[:-1, 7])
        return ControlOutput(
            att_cmd_rad=np.array([roll_cmd, pitch_cmd, yaw]),
            thrust_n=thrust,
            thrust_norm=thrust_norm,
            predicted_pos_enu_m=states[:, 0:3].copy(),
            predicted_inputs=plan,
            status="",
            solver_iterations=0,
            solve_time_s=0.0,
            controller=self.name,
        )

