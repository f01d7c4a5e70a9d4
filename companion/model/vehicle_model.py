"""The companion's own model of the vehicle (eq. 1 of the LMPC/NMPC paper), identified, never the plant's truth.

Frames: world ENU (z up), body FLU. Euler angles are intrinsic Z-Y-X (roll about x, pitch about y, yaw about z),
so with yaw 0 a positive pitch accelerates towards +x and a positive roll towards -y.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from pydantic import ConfigDict, Field, ValidationError, field_validator, model_validator

from companion.model.state_layout import MODEL_STATE
from flightcore.frames import matrix_from_euler_zyx
from flightcore.problems import located, render, yaml_problem
from flightcore.strict import StrictModel, field_problems
from flightcore.yaml_safe import safe_load

GRAVITY_MPS2 = 9.80665
PACKAGED_MODELS_DIR = Path(__file__).resolve().parent.parent / "vehicle_models"


class AttitudeAxis(StrictModel):
    """First-order attitude response t_dot = (k * t_cmd - t) / tau, identified from a step response."""

    model_config = ConfigDict(frozen=True)

    tau_s: float = Field(gt=0.0, le=2.0)
    gain: float = Field(gt=0.0, le=2.0)


class VehicleLimits(StrictModel):
    model_config = ConfigDict(frozen=True)

    max_tilt_rad: float = Field(default=0.6, gt=0.0, lt=1.5)
    min_thrust_n: float = Field(default=0.0, ge=0.0)
    max_thrust_n: float = Field(gt=0.0)
    max_speed_mps: float = Field(default=10.0, gt=0.0)

    @model_validator(mode="after")
    def _thrust_range(self) -> VehicleLimits:
        if self.min_thrust_n >= self.max_thrust_n:
            raise ValueError(f"min_thrust_n: must be below max_thrust_n ({self.max_thrust_n} N)")
        return self


class MeasurementNoise(StrictModel):
    """1 sigma of each measurement the EKF fuses, as ``mpcflight identify`` measured it (None: the source's
    default). A mission's ``estimation`` block still overrides these."""

    model_config = ConfigDict(frozen=True)

    position_m: float | None = Field(default=None, gt=0.0, le=10.0)
    velocity_mps: float | None = Field(default=None, gt=0.0, le=10.0)
    attitude_rad: float | None = Field(default=None, gt=0.0, le=0.5)


class VehicleModel(StrictModel):
    model_config = ConfigDict(frozen=True)

    name: str
    mass_kg: float = Field(gt=0.0, le=100.0)
    hover_thrust: float = Field(gt=0.05, lt=1.0, description="normalised thrust that hovers (MPC_THR_HOVER)")
    roll: AttitudeAxis
    pitch: AttitudeAxis
    yaw: AttitudeAxis
    drag_lin_n_per_mps: tuple[float, float, float] = Field(description="linear drag per world axis, N/(m/s)")
    limits: VehicleLimits
    attitude_delay_s: float = Field(
        default=0.0, ge=0.0, le=0.5,
        description="dead time from a setpoint reaching the autopilot to its attitude loop acting on it (s)",
    )
    thrust_delay_s: float | None = Field(
        default=None, ge=0.0, le=0.5,
        description="dead time of the thrust (s); None: the attitude's (a transport delay, in both alike)",
    )
    measurement_noise: MeasurementNoise | None = None

    @field_validator("drag_lin_n_per_mps")
    @classmethod
    def _drag_non_negative(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(c < 0.0 or not np.isfinite(c) for c in v):
            raise ValueError("drag coefficients must be finite and >= 0")
        return v

    @property
    def max_thrust_full_n(self) -> float:
        """Thrust at normalised 1.0, from the linear thrust map T = thrust_norm * m g / hover_thrust."""
        return self.mass_kg * GRAVITY_MPS2 / self.hover_thrust

    def thrust_n_to_norm(self, thrust_n: float) -> float:
        """Newtons to the autopilot's normalised thrust, clipped to [0, 1]."""
        return float(min(max(thrust_n / self.max_thrust_full_n, 0.0), 1.0))  # NaN stays NaN, as with np.clip

    def thrust_norm_to_n(self, thrust_norm: float) -> float:
        return float(thrust_norm) * self.max_thrust_full_n

    def with_hover_thrust(self, hover_thrust: float) -> VehicleModel:
        """This model with the thrust map calibrated to an autopilot's own hover thrust (MPC_THR_HOVER,
        MOT_THST_HOVER), validated as a file's value would be; mass, drag and attitude unchanged."""
        return VehicleModel.model_validate(self.model_dump() | {"hover_thrust": float(hover_thrust)})

    @property
    def tau_s(self) -> np.ndarray:
        return np.array([self.roll.tau_s, self.pitch.tau_s, self.yaw.tau_s])

    @property
    def gain(self) -> np.ndarray:
        return np.array([self.roll.gain, self.pitch.gain, self.yaw.gain])

    @property
    def drag(self) -> np.ndarray:
        return np.asarray(self.drag_lin_n_per_mps, dtype=float)


class VehicleModelError(ValueError):
    """A vehicle model file that cannot be used; the message names the file and each bad field."""


def load_vehicle_model(name_or_path: str | Path) -> VehicleModel:
    """Load a vehicle model by packaged name (``default_quad``) or path; errors name the file and the field."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PACKAGED_MODELS_DIR / f"{name_or_path}.yaml"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise VehicleModelError(f"{path}: no such vehicle model file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise VehicleModelError(f"{path}: cannot read the vehicle model: {exc}") from None
    try:
        data = safe_load(text)  # within flightcore.yaml_safe's limits (nesting depth, expanded size)
    except yaml.YAMLError as exc:  # a syntax error, or over a limit: at its line
        raise VehicleModelError(str(yaml_problem(exc, str(path)))) from None
    if not isinstance(data, dict):
        raise VehicleModelError(f"{path}: a vehicle model must be a YAML mapping, got {type(data).__name__}")
    try:
        return VehicleModel.model_validate(data)
    except ValidationError as exc:
        raise VehicleModelError(render(located(field_problems(exc, VehicleModel)[0], str(path)))) from None


def dynamics_enu(
    model: VehicleModel, state: np.ndarray, att_cmd_rad: np.ndarray, thrust_n: float, dist_enu_n: np.ndarray
) -> np.ndarray:
    """Eq. 1: state [p(3), v(3), roll, pitch, yaw] in ENU (``state_layout.MODEL_STATE``) -> its time derivative.

    ``att_cmd_rad`` is [roll_cmd, pitch_cmd, yaw_cmd]; ``dist_enu_n`` the disturbance force held constant.
    """
    v = state[MODEL_STATE.vel]
    att = state[MODEL_STATE.att]
    body_z_enu = matrix_from_euler_zyx(att[0], att[1], att[2])[:, 2]  # body FLU -> world ENU
    acc = (body_z_enu * thrust_n - model.drag * v + dist_enu_n) / model.mass_kg
    acc[2] -= GRAVITY_MPS2
    att_dot = (model.gain * np.asarray(att_cmd_rad) - att) / model.tau_s
    return np.concatenate([v, acc, att_dot])
