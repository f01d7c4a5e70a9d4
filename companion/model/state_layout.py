"""The companion's state and input vectors, one layout each, so no module hard-codes where a block sits.

Three state vectors share their first blocks (a slice of one is the same numbers in the others):

* ``EKF_STATE`` (12): ``[p_enu_m(3), v_enu_mps(3), roll, pitch, yaw (rad), d_enu_n(3)]``, the disturbance
  observer's; its first nine (``model``) are eq. 1's state.
* ``MODEL_STATE`` (9): eq. 1's ``[p, v, roll, pitch, yaw]`` (``companion.model.symbolic``,
  ``vehicle_model.dynamics_enu``), and the controllers' ``x0``. Its input ``MODEL_INPUT`` (4):
  ``[roll_cmd, pitch_cmd, yaw_cmd (rad), thrust_n]``.
* ``MPC_STATE`` (8): the MPCs' prediction state ``[p, v, roll, pitch]``, the yaw held outside the horizon
  (the LMPC and the hover LQR: heading-free roll/pitch, eq. 3; the NMPC: roll/pitch at the horizon's yaw).
  Its input ``MPC_INPUT`` (3): ``[roll_cmd, pitch_cmd, thrust_n]`` (the LMPC's thrust is the vertical part).

The names are the ones the run log writes (the covariance's ``state``). Slices and indices are plain ``slice``
and ``int`` objects: indexing NumPy arrays and CasADi symbols with them is what a literal would do.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class VectorLayout:
    """A flat vector's element names; subclasses add named slices (blocks) and indices (elements) into it."""

    names: tuple[str, ...]

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, slice) and not (0 <= value.start < value.stop <= self.size and value.step is None):
                raise ValueError(f"{type(self).__name__}.{f.name}: {value} is not a block of {self.size} elements")
            if isinstance(value, int) and not 0 <= value < self.size:
                raise ValueError(f"{type(self).__name__}.{f.name}: index {value} outside {self.size} elements")

    @property
    def size(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of the element called ``name`` (ValueError if there is none)."""
        return self.names.index(name)


@dataclass(frozen=True)
class StateLayout(VectorLayout):
    """What every state vector starts with: position, velocity (ENU) and the tilt."""

    pos: slice
    vel: slice
    pos_vel: slice  # position and velocity together
    att: slice  # the Euler angles the vector holds: roll, pitch (and yaw where there is one)
    tilt: slice  # roll and pitch
    roll: int
    pitch: int


@dataclass(frozen=True)
class ModelStateLayout(StateLayout):
    """Eq. 1's state: the tilt and the yaw."""

    yaw: int


@dataclass(frozen=True)
class EkfStateLayout(ModelStateLayout):
    """Eq. 1's state followed by the disturbance force the observer estimates."""

    dist: slice
    model: slice  # the part that is eq. 1's state (``MODEL_STATE``)


@dataclass(frozen=True)
class InputLayout(VectorLayout):
    """An attitude command and a thrust."""

    att_cmd: slice
    thrust: int


@dataclass(frozen=True)
class ModelInputLayout(InputLayout):
    """Eq. 1's input: the attitude command includes the yaw."""

    yaw_cmd: int


_POS_VEL = ("px", "py", "pz", "vx", "vy", "vz")

MODEL_STATE = ModelStateLayout(
    names=(*_POS_VEL, "roll", "pitch", "yaw"),
    pos=slice(0, 3), vel=slice(3, 6), pos_vel=slice(0, 6), att=slice(6, 9), tilt=slice(6, 8), roll=6, pitch=7, yaw=8,
)
EKF_STATE = EkfStateLayout(
    names=(*MODEL_STATE.names, "dx", "dy", "dz"),
    pos=slice(0, 3), vel=slice(3, 6), pos_vel=slice(0, 6), att=slice(6, 9), tilt=slice(6, 8), roll=6, pitch=7, yaw=8,
    dist=slice(9, 12), model=slice(0, 9),
)
MPC_STATE = StateLayout(
    names=(*_POS_VEL, "roll", "pitch"),
    pos=slice(0, 3), vel=slice(3, 6), pos_vel=slice(0, 6), att=slice(6, 8), tilt=slice(6, 8), roll=6, pitch=7,
)
MODEL_INPUT = ModelInputLayout(
    names=("roll_cmd", "pitch_cmd", "yaw_cmd", "thrust_n"), att_cmd=slice(0, 3), thrust=3, yaw_cmd=2,
)
MPC_INPUT = InputLayout(names=("roll_cmd", "pitch_cmd", "thrust_n"), att_cmd=slice(0, 2), thrust=2)
