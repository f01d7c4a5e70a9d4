"""``controller: {qp_solver: ...}``: the mission picks the LMPC's and the NMPC's QP method (docs/qp_backends.md)."""

from __future__ import annotations

import pytest

from companion.control.config import controller_config
from companion.control.lmpc import LinearMpc
from companion.control.nmpc import NonlinearMpc
from companion.mission.document import MissionError
from companion.mission.schema import parse_mission
from companion.model.vehicle_model import load_vehicle_model

MISSION = """\
name: qp
vehicle_model: default_quad
controller:
  type: {kind}
{extra}trajectory:
  type: hover
  position_enu_m: [0.0, 0.0, 1.0]
  duration_s: 2.0
"""


def mission(kind: str, solver: str | None):
    extra = f"  qp_solver: {solver}\n" if solver is not None else ""
    return parse_mission(MISSION.format(kind=kind, extra=extra), "qp.yaml")


@pytest.mark.parametrize("kind", ["lmpc", "nmpc"])
@pytest.mark.parametrize(("given", "flown"), [(None, "osqp+hpipm"), ("auto", "osqp+hpipm"), ("osqp", "osqp"),
                                              ("hpipm", "hpipm"), ("osqp+hpipm", "osqp+hpipm")])
def test_the_mission_picks_the_qp_method(kind: str, given: str | None, flown: str) -> None:
    cfg = controller_config(mission(kind, given), kind)
    assert cfg.qp_solver == (given or "auto")
    cls = LinearMpc if kind == "lmpc" else NonlinearMpc
    assert cls(load_vehicle_model("default_quad"), cfg).qp_solver == flown


def test_an_unknown_qp_method_is_refused_with_the_choices() -> None:
    with pytest.raises(MissionError, match=r"qp\.yaml:5:14: controller\.qp_solver: must be one of auto, osqp, hpipm"):
        mission("nmpc", "gurobi")
