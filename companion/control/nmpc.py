"""Nonlinear MPC of the paper (section II-D, eq. 10-14, Algorithm 2): RTI-SQP on CasADi + OSQP.

State xi_N = [p_enu(3), v_enu(3), roll, pitch] and input u_N = [roll_cmd, pitch_cmd, thrust_n] in the world
frame (Euler angles at the horizon's yaw); the prediction is eq. 1 by RK4 with the EKF disturbance held
(``nmpc_model``). Yaw is commanded outside the optimiser as for the LMPC (``yaw.YawCommander``) and held at
that command over the horizon (where a reduced-attitude autopilot such as PX4's points the thrust). Cost,
weights, terminal P, limits and OSQP settings are the LMPC's (``cfg``) except the (initial) rho, chosen for
this QP (``nmpc_qp.NMPC_RHO``; ``rho=None`` keeps the settings'); the vehicle's true tilt
cos(roll) cos(pitch) >= cos(max_tilt) bounds the predicted attitude, the disc the commands are checked against
bounds the commands (as its inscribed 16-gon), and the thrust is the thrust along body z, so eq. 9 has nothing
to do here. ``nmpc_qp`` has the QP.

Per solve (Algorithm 2): time-shift the last solution (primal and dual) by the reference time elapsed,
linearise the horizon around it and evaluate every row of ONE sparse QP with the pattern fixed at start-up
(one native CasADi call into preallocated arrays, ``nmpc_qp``), solve it with OSQP warm-started, step. The QP
is scaled once at set-up (``RtiQp.setup``): OSQP re-equilibrating it after every matrix update was half the
solve. The reference (the LMPC's exact trim and its pointwise rest) is one native call, and so is everything
after OSQP (unscaling, states and inputs, step, the plan handed on: ``_solution_function``). Further SQP
iterations run while ``max_sqp_iterations``, the solve budget (``cfg.solve_budget_s``) and the KKT threshold
allow; the first solve after a reset has no previous solution and iterates up to ``cold_iterations`` from
the reference trim's inputs flown from the measured state, time ignored (the paper's t_k = 0). ``warm_start``
seeds the guess from another controller's heading-free plan (LMPC -> NMPC switch).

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
from typing import Any

import casadi as ca
import numpy as np

from companion.control.commands import compensate_thrust, heading_free_plan, world_output
from companion.control.linear_model import HoverLinearModel, TrimWorkspace
from companion.control.mpc_common import check_reference, check_vector, terminal_cost
from companion.control.nmpc_model import NMPC_CFLAGS, NU, NX, PredictionModel
from companion.control.nmpc_qp import NMPC_RHO, RtiQp
from companion.control.qp_backends import hpipm_settings, resolve_qp_solver
from companion.control.registry import ControllerKind, register
from companion.control.types import ControlOutput, MpcConfig, PlanReplay, ReferenceWindow
from companion.control.yaw import YawCommander, hf_from_world, world_from_hf
from companion.model.state_layout import MODEL_STATE, MPC_INPUT, MPC_STATE
from companion.model.vehicle_model import VehicleModel
from flightcore import codegen


def reheading(roll_rad: Any, pitch_rad: Any, yaw_from_rad: Any, yaw_to_rad: Any) -> tuple[Any, Any]:
    """World Euler roll/pitch at ``yaw_to`` that point the body z axis where (roll, pitch) did at ``yaw_from``.

    Hands the measured tilt to the horizon's (commanded) yaw without changing the thrust direction. On floats
    (floats out) or CasADi symbols: the reference function builds the QP's first state with it.
    """
    cr, sr, cp, sp = ca.cos(roll_rad), ca.sin(roll_rad), ca.cos(pitch_rad), ca.sin(pitch_rad)
    bx, by, bz = sp * cr, -sr, cp * cr  # body z in the frame of yaw_from
    dy = yaw_from_rad - yaw_to_rad
    c, s = ca.cos(dy), ca.sin(dy)
    hx, hy = c * bx - s * by, s * bx + c * by  # ... and in the frame of yaw_to
    return ca.asin(ca.fmax(-1.0, ca.fmin(1.0, -hy))), ca.atan2(hx, bz)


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
        rho: float | None = NMPC_RHO,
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
        self.rho = rho
        self.dt_s = self.cfg.dt_s
        self.horizon_steps = n = self.cfg.horizon_steps
        self.limits = self.cfg.limits(model)
        self.lin = HoverLinearModel.build(model, self.dt_s)  # for the trim and the LMPC's terminal cost
        self._trim = TrimWorkspace(model, 1)  # its constants (mass, drag, minimum lift) for the native trim
        self._full_reference = self.cfg.reference_mode == "full"
        att, att_cmd = MPC_STATE.att, MPC_INPUT.att_cmd
        self._a_att = np.diag(self.lin.a[att, att]).copy()  # attitude_command_for's first-order step
        self._inv_b_att = 1.0 / np.diag(self.lin.b[att, att_cmd])
        w = self.cfg.weights
        self.p_term = p_term = terminal_cost(self.lin, w)  # the LMPC's
        self.prediction = PredictionModel(model, self.dt_s, n, substeps, compiled)
        pm = self.prediction
        self._qp = RtiQp(n, self.limits, w.q_diag, w.r_diag, p_term, pm.a_pattern, pm.b_pattern,
                         pm.horizon_function, compiled)
        self._bind_reference(compiled)
        self._setup_qp()
        # auto: OSQP while it converges in a few iterations (0.3 ms nominal), HPIPM once the bounds are active,
        # where OSQP ran into its 1000-iteration cap on most ticks (13 ms against 1.5; docs/qp_backends.md)
        self.qp_solver = resolve_qp_solver(self.cfg.qp_solver, "osqp+hpipm")
        if self.qp_solver != "osqp":
            self._qp.use_backend(self.qp_solver, **hpipm_settings(self.cfg.qp.eps_abs))
        self._bind_solution(compiled)
        # the last accepted solution, kept here (the solution function's buffers are rewritten by every solve)
        self._kept_states = np.zeros((n + 1, NX))
        self._kept_inputs = np.zeros((n, NU))
        self._kept_duals = np.zeros(self._qp.m)
        self._bind_shift(compiled)
        self._budget_s = self.cfg.solve_budget_s
        self._compiled = self.prediction.compiled and self._qp.compiled
        self._yaw = YawCommander(self.cfg.yaw_rate_max_radps, self.dt_s)
        self._grid_s = self.dt_s * np.arange(n + 1)
        self._guess: _Guess | None = None
        self._pending: tuple[np.ndarray | None, np.ndarray] | None = None
        self._plan: np.ndarray | None = None
        self._plan_tick = 0
        self._tick = 0
        self._has_solution = False

    def _reference_function(self) -> ca.Function:
        """The reference after eq. 1's exact trim as one function: world angles at the yaw, thrust, commands.

        ``TrimWorkspace.solve`` (the LMPC's ``HoverLinearModel.exact_trim``) written symbolically, so the whole
        reference is one native call (the numpy trim was ~30 array calls a tick): the demanded force
        m a + D v - d, its vertical part kept above the minimum lift, the tilt that points body z along it in
        the frame of the yaw (these are the world Euler angles at that yaw: eq. 3 there and back is the
        identity), the thrust along body z, and ``attitude_command_for`` ((next - a now) / b).
        tests/companion/test_nmpc.py checks it against ``exact_trim``. The same call hands the measured state ``x0`` to
        the horizon's yaw (``reheading``) as the QP's first state ``xi0``. Inputs and outputs laid out as the
        C-order numpy arrays they are bound to (a column per point).
        """
        k = self.horizon_steps + 1
        trim = self._trim
        pos, vel, acc = ca.SX.sym("pos", 3, k), ca.SX.sym("vel", 3, k), ca.SX.sym("acc", 3, k)
        dist, yaw = ca.SX.sym("dist", 3), ca.SX.sym("yaw")
        force = acc * trim.mass_kg + vel * ca.repmat(ca.DM(trim.drag), 1, k) - ca.repmat(dist, 1, k)
        fx, fy = force[0, :], force[1, :]
        fz = ca.fmax(force[2, :] + trim.m_g, trim.min_lift_n)  # no trim for free fall: keep some lift
        c, s = ca.cos(yaw), ca.sin(yaw)
        norm = ca.sqrt(fx * fx + fy * fy + fz * fz)
        roll = ca.asin(-(fy * c - fx * s) / norm)
        pitch = ca.atan2(fx * c + fy * s, fz)
        thrust = fz / (ca.cos(roll) * ca.cos(pitch))
        att = ca.vertcat(roll, pitch)
        a_att, inv_b = ca.DM(self._a_att), ca.DM(self._inv_b_att)
        u_att = (att[:, 1:] - att[:, :-1] * ca.repmat(a_att, 1, k - 1)) * ca.repmat(inv_b, 1, k - 1)
        xi_ref = ca.vertcat(pos, vel, att)
        u_ref = ca.vertcat(u_att, thrust[:, :-1])
        x0, m = ca.SX.sym("x0", MODEL_STATE.size), MODEL_STATE
        # the measured tilt at the horizon's yaw
        xi0 = ca.vertcat(x0[m.pos_vel], *reheading(x0[m.roll], x0[m.pitch], x0[m.yaw], yaw))
        return ca.Function(f"nmpc_ref_n{k - 1}", [pos, vel, acc, dist, yaw, x0], [xi_ref, u_ref, xi0],
                           ["pos", "vel", "acc", "dist", "yaw", "x0"], ["xi_ref", "u_ref", "xi0"])

    def _bind_reference(self, compiled: bool) -> None:
        """The reference function bound to its inputs and the QP's reference parameters (no copies)."""
        fn = self._reference_function()
        native = codegen.compile_functions([fn], f"nmpc_ref_{self.horizon_steps}") if compiled else None
        if native is not None:
            fn = native[fn.name()]
        n = self.horizon_steps
        xi_ref, u_ref = self._qp.reference_arrays
        xi0, dist, yaw = self._qp.measurement_arrays  # shared with the QP's data function: set once, read by both
        self._x0 = np.zeros(MODEL_STATE.size)
        args = [np.zeros(3 * (n + 1)), np.zeros(3 * (n + 1)), np.zeros(3 * (n + 1)), dist, yaw, self._x0]
        self._ref_bound = codegen.Bound(fn, args, [xi_ref.reshape(-1), u_ref.reshape(-1), xi0])
        self._ref_pos, self._ref_vel, self._ref_acc = (a.reshape(n + 1, 3) for a in args[:3])
        self._ref_dist, self._ref_yaw, self._xi0 = dist, yaw, xi0

    @property
    def solution(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last accepted solution (states (N+1, 8), inputs (N, 3)), world Euler angles: copies, for tests/logs."""
        return (self._kept_states.copy(), self._kept_inputs.copy()) if self._has_solution else None

    def _shift_function(self) -> ca.Function:
        """Algorithm 2 step 1 for the usual tick (one step on, same yaw) as one function: every stage one step on,
        the last input held, the last state eq. 12 from the one before under it, the first state the measured one.
        The numbers of the numpy path in ``_prepare_guess`` (the prediction model's stage for the new last state). The
        multipliers stay a numpy gather (``RtiQp.shift_duals``): as SX it unrolls to one line per row, slower from
        a cold cache."""
        n = self.horizon_steps
        xs, us = ca.SX.sym("states", NX, n + 1), ca.SX.sym("inputs", NU, n)
        dist, yaw, xi0 = ca.SX.sym("dist", 3), ca.SX.sym("yaw"), ca.SX.sym("xi0", NX)
        last = self.prediction.stage_symbolic(xs[:, n], us[:, n - 1], dist, yaw)
        states = ca.horzcat(xi0, xs[:, 2:], last)
        inputs = ca.horzcat(us[:, 1:], us[:, n - 1])
        return ca.Function(f"nmpc_shift_n{n}", [xs, us, dist, yaw, xi0], [states, inputs],
                           ["states", "inputs", "dist", "yaw", "xi0"], ["guess_states", "guess_inputs"])

    def _bind_shift(self, compiled: bool) -> None:
        """The shift function from the kept solution into the QP's guess storage, at this tick's dist, yaw, xi0."""
        fn = self._shift_function()
        native = codegen.compile_functions([fn], f"nmpc_shift_{self.horizon_steps}", NMPC_CFLAGS) if compiled else None
        if native is not None:
            fn = native[fn.name()]
        guess_x, guess_u = self._qp.guess_arrays
        args = [self._kept_states.reshape(-1), self._kept_inputs.reshape(-1), self._ref_dist, self._ref_yaw, self._xi0]
        self._shift = codegen.Bound(fn, args, [guess_x.reshape(-1), guess_u.reshape(-1)])

    def _solution_function(self) -> ca.Function:
        """Everything after OSQP as one function: unscale x and y (``RtiQp.unscaling``), the states and inputs
        they stand for (deviations from the reference), the step from the guess (inf-norm), the plan in the
        heading-free, vertical-thrust form (eq. 3 inverse, eq. 9) and a sum that is NaN/inf if x is not finite.
        """
        n, qp = self.horizon_steps, self._qp
        # MX: its C code loops over the vectors (SX would unroll ~3000 scalar lines, slow from a cold cache)
        x_s, y_s = ca.MX.sym("x_s", qp.nz), ca.MX.sym("y_s", qp.m)
        sd, se_c, dev = ca.MX.sym("sd", qp.nz), ca.MX.sym("se_c", qp.m), ca.MX.sym("dev", qp.nz)
        xi_ref, u_ref, yaw = ca.MX.sym("xi_ref", NX, n + 1), ca.MX.sym("u_ref", NU, n), ca.MX.sym("yaw")
        z = x_s * sd
        states = xi_ref + ca.reshape(z[: qp.nxs], NX, n + 1)
        inputs = u_ref + ca.reshape(z[qp.nxs :], NU, n)
        c, s = ca.cos(yaw), ca.sin(yaw)
        roll, pitch = inputs[MPC_INPUT.att_cmd.start, :], inputs[MPC_INPUT.att_cmd.start + 1, :]
        tilt_cos = ca.cos(states[MPC_STATE.roll, :n]) * ca.cos(states[MPC_STATE.pitch, :n])
        plan = ca.vertcat(c * roll - s * pitch, s * roll + c * pitch,  # hf_from_world
                          inputs[MPC_INPUT.thrust, :] * tilt_cos)
        step = ca.mmax(ca.fabs(z - dev))
        names_in = ["x_s", "y_s", "sd", "se_c", "dev", "xi_ref", "u_ref", "yaw"]
        return ca.Function(f"nmpc_solution_n{n}", [x_s, y_s, sd, se_c, dev, xi_ref, u_ref, yaw],
                           [states, inputs, plan, y_s / se_c, states[MPC_STATE.pos, :], step, ca.sum1(z)], names_in,
                           ["states", "inputs", "plan", "y", "pos", "step", "check"])

    def _bind_solution(self, compiled: bool) -> None:
        """The solution function bound to OSQP's copied-in x and y, the QP's scaling, deviation and reference."""
        fn = self._solution_function()
        native = codegen.compile_functions([fn], f"nmpc_solution_{self.horizon_steps}") if compiled else None
        if native is not None:
            fn = native[fn.name()]
        n, qp = self.horizon_steps, self._qp
        sd, se_c = qp.unscaling
        xi_ref, u_ref = qp.reference_arrays
        self._sol_x, self._sol_y, self._sol_yaw = np.zeros(qp.nz), np.zeros(qp.m), np.zeros(1)
        args = [self._sol_x, self._sol_y, sd, se_c, qp.dev, xi_ref.reshape(-1), u_ref.reshape(-1), self._sol_yaw]
        self._sol_states, self._sol_inputs, self._sol_plan = np.zeros((n + 1, NX)), np.zeros((n, NU)), np.zeros((n, NU))
        self._sol_duals, self._sol_pos = np.zeros(qp.m), np.zeros((n + 1, 3))
        self._sol_step, self._sol_check = np.zeros(1), np.zeros(1)
        res = [self._sol_states, self._sol_inputs, self._sol_plan, self._sol_duals, self._sol_pos, self._sol_step,
               self._sol_check]
        self._solution = codegen.Bound(fn, [a.reshape(-1) for a in args], [a.reshape(-1) for a in res])

    def _setup_qp(self) -> None:
        """OSQP set up on the hover problem, so its scaling sees the values flight will bring."""
        n = self.horizon_steps
        xi_ref, u_ref = self.reference(ReferenceWindow.hover(np.zeros(3), n, self.dt_s), np.zeros(3), 0.0)
        qp = self._qp
        qp.set_parameters(xi_ref[0], xi_ref, u_ref, np.zeros(3), 0.0, qp.bounds(xi_ref[0]))
        if not qp.assemble(xi_ref, u_ref, qp.y):
            raise ValueError("the hover QP is not finite: check the vehicle model")
        self._qp.setup(self.cfg.osqp_kwargs(), self.rho)

    # --- Controller protocol -------------------------------------------------------------------------

    def reset(self) -> None:
        self._qp.reset()
        self._yaw.reset()
        self._guess = None
        self._pending = None
        self._plan = None
        self._has_solution = False

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        self._tick += 1  # a tick elapses even when the input is rejected, so shifted plans stay aligned
        x0 = check_vector("x0", x0, MODEL_STATE.size)
        dist = check_vector("dist_enu_n", dist_enu_n, 3)
        check_reference(ref, self.horizon_steps, self.dt_s, self._grid_s)  # the LMPC's grid contract
        t_start = time.perf_counter()
        yaw_ref = None if ref.yaw_rad is None else float(ref.yaw_rad[0])
        yaw = self._yaw.update(x0[MODEL_STATE.yaw].item(), yaw_ref)
        self._x0[:] = x0
        xi_ref, u_ref = self.reference(ref, dist, yaw)
        xi0, dist = self._xi0, self._ref_dist  # x0 at the horizon's yaw (``reheading``), the QP's own storage
        t0_s = ref.t_s[0].item()
        guess, source = self._prepare_guess(xi0, dist, yaw, t0_s, xi_ref, u_ref)
        states, inputs, y = guess.states, guess.inputs, guess.duals
        cold = source == "reference"
        budget = math.inf if cold else self._budget_s
        max_it = self.cold_iterations if cold else self.max_sqp_iterations
        qp = self._qp
        qp.set_parameters(xi0, xi_ref, u_ref, dist, yaw, qp.bounds(xi0))
        status, qp_iters, sqp_iters, kkt, step = "solved", 0, 0, math.nan, math.nan
        assembled_at_final = solved = False
        sol_x, sol_y, accepted_statuses = self._sol_x, self._sol_y, self.cfg.accepted_statuses
        self._sol_yaw[0] = yaw  # the plan's heading-free frame
        for it in range(max_it):
            t_it = time.perf_counter()
            if not qp.assemble(states, inputs, y):
                status = "error"
                break
            assembled_at_final = True
            if it > 0:
                kkt = qp.kkt_residual(y)
                if kkt <= self.kkt_tol:
                    break
            x_s, y_s, status, iters = qp.solve_scaled(y)
            qp_iters += iters
            sqp_iters += 1
            sol_x[:] = x_s
            sol_y[:] = y_s
            self._solution.eval()  # unscaled: states, inputs, duals, plan, step (buffers, until the next eval)
            states, inputs, solved = self._sol_states, self._sol_inputs, True
            step = float(self._sol_step[0]) if math.isfinite(self._sol_check[0]) else math.nan
            if not math.isfinite(step):
                states.fill(math.nan)
                inputs.fill(math.nan)
            assembled_at_final = False
            if status not in accepted_statuses or not math.isfinite(step):
                break  # reported, but never kept as the next guess
            y = self._sol_duals
            if it + 1 < max_it:
                now = time.perf_counter()
                if (now - t_start) + (now - t_it) > budget:  # another iteration like this one would overrun
                    break
        accepted = status in accepted_statuses
        if accepted and self.report_kkt and not assembled_at_final:
            qp.assemble(states, inputs, y)
            kkt = qp.kkt_residual(y)
        if solved:  # the plan and positions leave with the output: out of the buffers the next solve overwrites
            plan, pos = self._sol_plan.copy(), self._sol_pos.copy()
        else:
            plan, pos = heading_free_plan(states, inputs, yaw), states[:, MPC_STATE.pos].copy()
        if accepted:
            np.copyto(self._kept_states, states)  # kept for the next tick's shift (and ``solution``)
            np.copyto(self._kept_inputs, inputs)
            np.copyto(self._kept_duals, y)
            states, inputs = self._kept_states, self._kept_inputs
            self._guess = _Guess(states, inputs, yaw, t0_s, self._kept_duals)
            self._has_solution = True
        elif status == "error":
            self._guess = None  # the guess itself is broken: start again from the reference
        elif source == "warm_start":
            self._guess = guess  # a failed QP keeps the seed (the next solve shifts it); a shifted guess stays too
        out, finite = self._output(inputs, plan, pos, yaw)
        out.status = status
        out.solver_iterations = qp_iters
        out.solve_time_s = time.perf_counter() - t_start
        out.info = {
            "sqp_iterations": sqp_iters,
            "kkt_residual": kkt,
            "guess": source,
            "step_inf_norm": step,
            "compiled": self._compiled,
            "qp_solver": getattr(qp.solver, "last_used", self.qp_solver),
        }
        if accepted and finite:
            self._plan = plan
            self._plan_tick = self._tick
        return out

    # --- pieces, public for tests, the app and the benchmark ------------------------------------------

    def reference(self, ref: ReferenceWindow, dist_enu_n: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(xi_ref (N+1, 8), u_ref (N, 3)) in world Euler angles at ``yaw_rad``: eq. 1's exact trim.

        Views into the QP's parameter storage, valid until the next call (``solve`` calls it every tick).

        The same trim as the LMPC's (``HoverLinearModel.exact_trim``, compensating d), with the thrust along
        body z instead of its vertical part; in "position" mode velocity and acceleration are hover's.
        """
        n1 = self.horizon_steps + 1
        self._ref_pos[:] = ref.pos_enu_m[:n1]
        if self._full_reference:  # "position": velocity and acceleration stay hover's zeros
            self._ref_vel[:] = ref.vel_enu_mps[:n1]
            self._ref_acc[:] = ref.acc_enu_mps2[:n1]
        if dist_enu_n is not self._ref_dist:
            self._ref_dist[:] = dist_enu_n
        self._ref_yaw[0] = yaw_rad
        self._ref_bound.eval()  # and the QP's xi0 from the measured state ``solve`` put in ``_x0``
        xi_ref, u_ref = self._qp.reference_arrays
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
        r, p, thrust, max_tilt = MPC_STATE.roll, MPC_STATE.pitch, MPC_INPUT.thrust, self.limits.max_tilt_rad
        inputs = np.array(inputs_hf, dtype=float)
        inputs[:, 0], inputs[:, 1] = world_from_hf(inputs_hf[:, 0], inputs_hf[:, 1], yaw)
        rollout = states_hf is None
        if rollout:
            states = np.empty((n + 1, NX))
        else:
            states = np.array(states_hf, dtype=float)
            states[:, r], states[:, p] = world_from_hf(states_hf[:, r], states_hf[:, p], yaw)
        states[0] = xi0
        for k in range(n):
            inputs[k, thrust] = compensate_thrust(inputs_hf[k, thrust], states[k, r], states[k, p], max_tilt)
            if rollout:
                states[k + 1] = self.prediction.step(states[k], inputs[k], dist, yaw)
        return states, inputs


    # --- internals ---------------------------------------------------------------------------------------

    def _prepare_guess(
        self, xi0: np.ndarray, dist: np.ndarray, yaw: float, t0_s: float, xi_ref: np.ndarray, u_ref: np.ndarray
    ) -> tuple[_Guess, str]:
        """Algorithm 2 step 1: the initial guess, its first state the measured one."""
        n = self.horizon_steps
        if self._pending is not None:
            x_hf, u_hf = self._pending
            self._pending = None
            states, inputs = self.guess_from_plan(x_hf, u_hf, xi0, dist, yaw)
            return _Guess(states, inputs, yaw, t0_s, np.zeros(self._qp.m)), "warm_start"
        g = self._guess
        shift = None if g is None else round((t0_s - g.t0_s) / self.dt_s)
        if g is None or shift is None or shift < 0 or shift >= n:  # the reference trim's inputs, flown from xi0
            states = self.prediction.rollout(xi0, u_ref, dist, yaw)
            return _Guess(states, u_ref.copy(), yaw, t0_s, np.zeros(self._qp.m)), "reference"
        states, inputs = self._qp.guess_arrays  # straight into the QP's parameters (assemble reads them there)
        if shift == 1 and g.states is self._kept_states and yaw == g.yaw_rad and dist is self._ref_dist:
            self._shift.eval()  # the usual tick: the numpy path below in one native call
            return _Guess(states, inputs, yaw, t0_s, self._qp.shift_duals(g.duals, 1)), "shifted"
        inputs[: n - shift] = g.inputs[shift:]
        inputs[n - shift :] = g.inputs[-1]
        states[: n + 1 - shift] = g.states[shift:]
        for k in range(n + 1 - shift, n + 1):  # extend the horizon with the last input held
            self.prediction.step_into(states[k], states[k - 1], g.inputs[-1], dist, g.yaw_rad)
        if yaw != g.yaw_rad:  # same heading-free tilt, new heading (eq. 3 both ways)
            for arr, sl in ((states, MPC_STATE.att), (inputs, MPC_INPUT.att_cmd)):
                roll_hf, pitch_hf = hf_from_world(arr[:, sl.start], arr[:, sl.start + 1], g.yaw_rad)
                arr[:, sl.start], arr[:, sl.start + 1] = world_from_hf(roll_hf, pitch_hf, yaw)
        states[0] = xi0
        return _Guess(states, inputs, yaw, t0_s, self._qp.shift_duals(g.duals, shift)), "shifted"

    def _output(
        self, inputs: np.ndarray, plan: np.ndarray, pos_enu_m: np.ndarray, yaw: float
    ) -> tuple[ControlOutput, bool]:
        """``commands.world_output`` for this controller (status and timing filled in by ``solve``)."""
        return world_output(self.model, self.limits, inputs[0], plan, pos_enu_m, yaw, self.name)


register(ControllerKind(
    name="nmpc", factory=NonlinearMpc, recipe=True, warm_start=True,
    summary="the paper's nonlinear MPC: eq. 1 by RK4, RTI-SQP on CasADi + OSQP",
))
