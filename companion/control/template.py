"""The template of a controller: a small, complete, registered one to copy (docs/controllers.md walks through it).

In the spirit of RotorPy's ``controller_template.py``: the least a controller must do to fly in this project,
every part of the ``Controller`` protocol (companion/control/types.py) filled in, nothing borrowed from the
LMPC or NMPC classes. Kind ``"template"``: an LQR about the reference. Each tick it takes the reference's
trim (the tilt and vertical thrust that give the reference acceleration against the disturbance estimate, on
the hover linearisation of eq. 1), applies ``u = u_ref - K (xi - xi_ref)`` with the infinite-horizon LQR gain
of the MPC's own weights, and rolls the same law out over the horizon through the linear model: that roll-out
is the prediction (``/companion/prediction``) and the plan the fallback chain replays if a later tick fails.

It is registered when this module is imported, not a built-in kind: no mission names it (the schema's
``controller.type`` does not list it); tests build it through the registry and fly it in the in-process closed
loop (tests/companion/test_controller_registry.py).
"""

from __future__ import annotations

import time

import numpy as np

from companion.control.commands import command_from_plan_input
from companion.control.linear_model import HoverLinearModel, lqr_gain
from companion.control.mpc_common import check_reference, check_vector
from companion.control.registry import ControllerKind, register
from companion.control.types import ControlOutput, MpcConfig, ReferenceWindow
from companion.control.yaw import YawCommander, hf_from_world
from companion.model.state_layout import MODEL_STATE, MPC_INPUT, MPC_STATE
from companion.model.vehicle_model import VehicleModel


class TemplateController:
    """An LQR tracker about the reference trim (Controller protocol). ``x0`` ENU [p, v, roll, pitch, yaw]."""

    name = "template"  # the kind's name: ControlOutput.controller, the fallback chain's name, the log

    def __init__(self, model: VehicleModel, cfg: MpcConfig | None = None) -> None:
        # Set-up, once: everything that does not change between ticks (models, gains, solver structures).
        self.model = model
        self.cfg = cfg if cfg is not None else MpcConfig()
        self.dt_s = self.cfg.dt_s  # the caller ticks at this period and samples the reference at it
        self.horizon_steps = n = self.cfg.horizon_steps  # the reference window has at least n + 1 points
        self.limits = self.cfg.limits(model)  # the model's limits, tightened by the configuration's
        self.lin = HoverLinearModel.build(model, self.dt_s)
        w = self.cfg.weights
        self.k_lqr = lqr_gain(self.lin.a, self.lin.b, w.q_diag, w.r_diag)
        self._yaw = YawCommander(self.cfg.yaw_rate_max_radps, self.dt_s)  # yaw is commanded outside the plan
        self._grid_s = self.dt_s * np.arange(n + 1)
        self._xi = np.empty((n + 1, MPC_STATE.size))  # the hover model's [p, v, roll_hf, pitch_hf]
        self._u = np.empty((n, MPC_INPUT.size))  # [roll_cmd_hf, pitch_cmd_hf, thrust_z_n]

    # --- Controller protocol -------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget what carries over between ticks: here only the held yaw (an MPC also drops its warm start)."""
        self._yaw.reset()

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        """One tick: the estimate ``x0``, the EKF's force ``dist_enu_n`` (N, held), the reference from now on."""
        x0 = check_vector("x0", x0, MODEL_STATE.size)  # malformed input raises: the fallback chain falls back
        dist = check_vector("dist_enu_n", dist_enu_n, 3)
        check_reference(ref, self.horizon_steps, self.dt_s, self._grid_s)
        t_start = time.perf_counter()
        n, lin = self.horizon_steps, self.lin
        yaw_ref = None if ref.yaw_rad is None else float(ref.yaw_rad[0])
        roll, pitch, yaw = (float(x0[i]) for i in (MODEL_STATE.roll, MODEL_STATE.pitch, MODEL_STATE.yaw))
        yaw_cmd = self._yaw.update(yaw, yaw_ref)
        vel, acc = ref.vel_enu_mps[: n + 1], ref.acc_enu_mps2[: n + 1]
        att_hf_ref, thrust_z_ref = lin.trim(vel, acc, dist)
        xi_ref = np.hstack([ref.pos_enu_m[: n + 1], vel, att_hf_ref])  # MPC_STATE's order: p, v, tilt
        u_ref = np.column_stack([lin.attitude_command_for(att_hf_ref[:-1], att_hf_ref[1:]), thrust_z_ref[:-1]])
        xi, u, affine = self._xi, self._u, lin.affine_term(dist)
        xi[0, MPC_STATE.pos_vel] = x0[MODEL_STATE.pos_vel]
        xi[0, MPC_STATE.att] = hf_from_world(roll, pitch, yaw)
        for k in range(n):  # the law rolled out: the prediction, and a plan in the heading-free input form
            u[k] = u_ref[k] - self.k_lqr @ (xi[k] - xi_ref[k])
            xi[k + 1] = lin.a @ xi[k] + lin.b @ u[k] + affine
        att_now = x0[MODEL_STATE.att]
        att_cmd, thrust_n, thrust_norm = command_from_plan_input(self.model, self.limits, u[0], att_now, yaw_cmd)
        return ControlOutput(
            att_cmd_rad=att_cmd,
            thrust_n=thrust_n,
            thrust_norm=thrust_norm,
            predicted_pos_enu_m=xi[:, MPC_STATE.pos].copy(),
            predicted_inputs=u.copy(),  # [roll_cmd_hf, pitch_cmd_hf, thrust_z_n], what the fallback replays
            status="solved",  # no solver to fail: an accepted status (MpcConfig.accepted_statuses)
            solver_iterations=0,
            solve_time_s=time.perf_counter() - t_start,  # the fallback chain holds this to cfg.solve_budget_s
            controller=self.name,
        )


register(ControllerKind(
    name="template", factory=TemplateController,
    summary="the controller template: an LQR about the reference trim, rolled out over the horizon",
))
