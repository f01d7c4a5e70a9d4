"""The plant's true airframe: mass, inertia, rotor geometry, motor and drag coefficients, from a YAML file.

Body frame FRD (x forward, y right, z down). Rotor ``spin`` is the propeller's turning sense seen from above:

* ``spin: +1`` counter-clockwise seen from above (PX4 "CCW"): the reaction torque on the body is
  ``+k_m omega^2`` about body +z (down), i.e. it yaws the vehicle nose-right (clockwise seen from above).
* ``spin: -1`` clockwise seen from above (PX4 "CW"): reaction torque ``-k_m omega^2`` about body +z.

So speeding up the ``+1`` rotors yaws right, as with PX4's mixer (motors 1 and 2 of a quad X have yaw +1).
If ``rotors`` is omitted a quad X of ``arm_length_m`` in PX4 motor order is generated.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ConfigDict, Field, ValidationError, field_validator, model_validator

from flightcore.problems import located, render, yaml_problem
from flightcore.strict import StrictModel, field_problems
from flightcore.yaml_safe import safe_load

GRAVITY_MPS2 = 9.80665
AIRFRAMES_DIR = Path(__file__).resolve().parent.parent / "airframes"

Vec3 = tuple[float, float, float]


class AirframeError(ValueError):
    """A bad airframe file; the message names the file and the field (or YAML line)."""


MAX_ROTOR_DISTANCE_M = 10.0  # as arm_length_m: no multirotor is larger
MIN_HOVER_THRUST_NORM = 0.05  # thrust-to-weight above 20 is no airframe
MAX_TORQUE_THRUST_RATIO_M = 1.0
MIN_MOTOR_TAU_S = 0.001
MIN_GYRATION_M = 0.001
MAX_BODY_DRAG = 100.0  # N/(m/s) linear, N/(m/s)^2 quadratic: the shipped airframes are below 0.5


class Rotor(StrictModel):
    model_config = ConfigDict(frozen=True)

    position_frd_m: Vec3
    spin: int = Field(description="+1: CCW seen from above, yaw torque +k_m w^2 about body z; -1: CW")

    @field_validator("position_frd_m")
    @classmethod
    def _within_reach(cls, v: Vec3) -> Vec3:
        if math.hypot(*v) > MAX_ROTOR_DISTANCE_M:
            raise ValueError(f"must be within {MAX_ROTOR_DISTANCE_M:g} m of the centre of mass")
        return v

    @field_validator("spin", mode="before")
    @classmethod
    def _spin_sign(cls, v: Any) -> int:
        if isinstance(v, bool) or v not in (1, -1):
            raise ValueError("must be +1 or -1")
        return int(v)


def quad_x_rotors(arm_length_m: float) -> list[dict[str, Any]]:
    """PX4 quad X order: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW."""
    a = arm_length_m / np.sqrt(2.0)
    return [
        {"position_frd_m": (a, a, 0.0), "spin": 1},
        {"position_frd_m": (-a, -a, 0.0), "spin": 1},
        {"position_frd_m": (a, -a, 0.0), "spin": -1},
        {"position_frd_m": (-a, a, 0.0), "spin": -1},
    ]


class Airframe(StrictModel):
    model_config = ConfigDict(frozen=True)  # read once, shared by the whole simulation

    name: str = Field(min_length=1)
    mass_kg: float = Field(gt=0.0, le=1000.0)
    inertia_kgm2: Vec3 = Field(description="principal inertia Ixx, Iyy, Izz about body FRD axes")
    arm_length_m: float = Field(gt=0.0, le=10.0, description="centre to propeller axis")
    rotors: list[Rotor] = Field(min_length=3)
    thrust_coeff_n_per_radps2: float = Field(gt=0.0, description="k_f: rotor thrust = k_f omega^2")
    torque_coeff_nm_per_radps2: float = Field(ge=0.0, description="k_m: reaction torque = k_m omega^2")
    motor_tau_s: float = Field(gt=0.0, le=1.0, description="first-order motor (rotor speed) time constant")
    rotor_speed_max_radps: float = Field(gt=0.0, le=1e4, description="10^4 rad/s is ~95,000 rpm")
    rotor_speed_min_radps: float = Field(ge=0.0, description="idle speed of a running motor")
    drag_lin_n_per_mps: Vec3 = Field(description="body drag linear in airspeed, per body FRD axis")
    drag_quad_n_per_mps2: Vec3 = Field(description="body drag quadratic in airspeed, per body FRD axis")
    rotor_drag_coeff: float = Field(
        ge=0.0, le=0.01, description="rotor (induced) drag per rotor in the rotor plane: N per (rad/s * m/s)"
    )

    @model_validator(mode="before")
    @classmethod
    def _default_rotors(cls, data: Any) -> Any:
        if (
            isinstance(data, dict)
            and "rotors" not in data
            and isinstance(data.get("arm_length_m"), int | float)
        ):
            data = {**data, "rotors": quad_x_rotors(float(data["arm_length_m"]))}
        return data

    @field_validator("inertia_kgm2")
    @classmethod
    def _inertia_physical(cls, v: Vec3) -> Vec3:
        ixx, iyy, izz = v
        if min(v) <= 0.0:
            raise ValueError("components must be > 0")
        if ixx + iyy < izz or iyy + izz < ixx or izz + ixx < iyy:
            raise ValueError("violates the triangle inequality (no rigid body has these principal moments)")
        return v

    @field_validator("drag_lin_n_per_mps", "drag_quad_n_per_mps2")
    @classmethod
    def _drag_plausible(cls, v: Vec3) -> Vec3:
        if max(v) > MAX_BODY_DRAG:  # beyond any airframe, and stiff enough to make the physics diverge
            raise ValueError(f"components must be <= {MAX_BODY_DRAG:g}")
        return v

    @field_validator("motor_tau_s")
    @classmethod
    def _motor_integrable(cls, v: float) -> float:
        if v < MIN_MOTOR_TAU_S:  # the 500 Hz physics (RK4) would diverge; real motors are 10..100 ms
            raise ValueError(f"must be at least {MIN_MOTOR_TAU_S} s")
        return v

    @field_validator("drag_lin_n_per_mps", "drag_quad_n_per_mps2")
    @classmethod
    def _drag_non_negative(cls, v: Vec3) -> Vec3:
        if any(c < 0.0 for c in v):
            raise ValueError("components must be >= 0")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> Airframe:
        gyration_m = [math.sqrt(i / self.mass_kg) for i in self.inertia_kgm2]
        if not (min(gyration_m) >= MIN_GYRATION_M and max(gyration_m) <= MAX_ROTOR_DISTANCE_M):
            raise ValueError(
                f"inertia_kgm2: radii of gyration sqrt(I / m) must lie in {MIN_GYRATION_M * 1000:g} mm .. "
                f"{MAX_ROTOR_DISTANCE_M:g} m for {self.mass_kg} kg"
            )
        if self.rotor_speed_min_radps >= self.rotor_speed_max_radps:
            raise ValueError("rotor_speed_min_radps: must be below rotor_speed_max_radps")
        if self.hover_thrust_norm >= 0.95:
            raise ValueError(
                f"thrust_coeff_n_per_radps2: max thrust {self.max_thrust_n:.2f} N cannot lift "
                f"{self.mass_kg} kg with margin (hover thrust {self.hover_thrust_norm:.2f} of max)"
            )
        if not self.hover_thrust_norm >= MIN_HOVER_THRUST_NORM:
            raise ValueError(
                f"thrust_coeff_n_per_radps2: max thrust {self.max_thrust_n:.3g} N is over "
                f"{1 / MIN_HOVER_THRUST_NORM:g} times the weight of {self.mass_kg} kg: not a multirotor"
            )
        if self.torque_coeff_nm_per_radps2 > MAX_TORQUE_THRUST_RATIO_M * self.thrust_coeff_n_per_radps2:
            raise ValueError(
                f"torque_coeff_nm_per_radps2: k_m / k_f above {MAX_TORQUE_THRUST_RATIO_M:g} m is not a propeller "
                "(typically 0.01..0.05 m)"
            )
        idle_n = len(self.rotors) * self.thrust_coeff_n_per_radps2 * self.rotor_speed_min_radps**2
        if idle_n >= self.mass_kg * GRAVITY_MPS2:
            raise ValueError("rotor_speed_min_radps: idle thrust lifts the vehicle, it could never land")
        return self

    @property
    def n_rotors(self) -> int:
        return len(self.rotors)

    @property
    def rotor_thrust_max_n(self) -> float:
        return self.thrust_coeff_n_per_radps2 * self.rotor_speed_max_radps**2

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust with every motor at full speed."""
        return self.n_rotors * self.rotor_thrust_max_n

    @property
    def hover_thrust_norm(self) -> float:
        """Normalised collective thrust that hovers under the linear thrust map (PX4 MPC_THR_HOVER)."""
        return self.mass_kg * GRAVITY_MPS2 / self.max_thrust_n

    @property
    def rotor_positions_frd_m(self) -> np.ndarray:
        return np.array([r.position_frd_m for r in self.rotors], dtype=float)

    @property
    def rotor_spins(self) -> np.ndarray:
        return np.array([r.spin for r in self.rotors], dtype=float)

    @property
    def inertia_diag_kgm2(self) -> np.ndarray:
        return np.asarray(self.inertia_kgm2, dtype=float)

    def allocation_matrix(self) -> np.ndarray:
        """(4, n): rotor thrusts (N) -> [collective thrust (N, along -z), roll, pitch, yaw torque (N m, FRD)].

        Thrust acts along body -z at each rotor, torque r x [0, 0, -T] = [-y T, x T, 0], plus the reaction
        torque spin * (k_m / k_f) * T about body z. The dynamics and any mixer use this one matrix.
        """
        pos = self.rotor_positions_frd_m
        ratio = self.torque_coeff_nm_per_radps2 / self.thrust_coeff_n_per_radps2
        return np.vstack([np.ones(self.n_rotors), -pos[:, 1], pos[:, 0], self.rotor_spins * ratio])


def parse_airframe(data: Any, source: str = "<airframe>") -> Airframe:
    """Validate an already-parsed mapping; errors name ``source`` and each bad field."""
    if not isinstance(data, dict):
        raise AirframeError(f"{source}: an airframe must be a YAML mapping, got {type(data).__name__}")
    try:
        return Airframe.model_validate(data)
    except ValidationError as exc:
        raise AirframeError(render(located(field_problems(exc, Airframe)[0], source))) from None


def resolve_airframe_path(name_or_path: str | Path) -> Path:
    """A bare name (no suffix, no directory) is a packaged airframe; anything else is a path."""
    text = str(name_or_path)
    if isinstance(name_or_path, str) and "/" not in text and "\\" not in text and not Path(text).suffix:
        return AIRFRAMES_DIR / f"{text}.yaml"
    return Path(name_or_path)


def available_airframes() -> list[str]:
    return sorted(p.stem for p in AIRFRAMES_DIR.glob("*.yaml"))


def load_airframe(name_or_path: str | Path) -> Airframe:
    """Load ``plant/airframes/<name>.yaml`` for a bare name, else the file at the path."""
    path = resolve_airframe_path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise AirframeError(
            f"{path}: no such airframe file (packaged airframes: {', '.join(available_airframes())})"
        ) from None
    except (OSError, ValueError) as exc:  # ValueError: undecodable text, a NUL in the name
        raise AirframeError(f"{path}: cannot read: {exc}") from None
    try:
        data = safe_load(text)  # within flightcore.yaml_safe's limits (nesting depth, expanded size)
    except yaml.YAMLError as exc:  # a syntax error, or over a limit: at its line
        raise AirframeError(str(yaml_problem(exc, str(path)))) from None
    return parse_airframe(data, str(path))
