"""Replay a flight log's LMPC ticks offline: the OSQP iteration counts and statuses of each tick, as flown
and as the controller would solve them now (or with the pre-fix constraints).

Each tick is rebuilt from the log: the mission and vehicle model attached to it (with the autopilot's hover
thrust), the EKF estimate the controller started from (``/companion/estimate``: x0 and the disturbance), the
reference window ``mission_reference`` gives at the logged mission times (placed where the
``companion.mission`` event says, with the logged heading), solved in order so that the warm starts chain
as in flight. No time limit, so the counts do not depend on the machine.

    .venv/bin/python bench/replay_lmpc_log.py /tmp/exp/lissajous_2-2.mcap [--dump-ticks tests/fixture.json]
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from companion.control.config import LMPC_REALTIME_MAX_ITER, controller_config
from companion.control.lmpc import LinearMpc
from companion.control.types import MpcConfig, QpSettings, ReferenceWindow
from companion.mission.reference import mission_reference
from companion.mission.schema import parse_mission
from companion.model.vehicle_model import VehicleModel
from mpcflight.logread import read_attachments, read_messages

_PLACED = re.compile(r"take-off point \[([-\d.e]+), ([-\d.e]+), ([-\d.e]+)\]")


@dataclass
class Ticks:
    """What the controller saw at each logged tick, and what it answered in flight."""

    x0: np.ndarray  # (K, 9)
    dist: np.ndarray  # (K, 3)
    windows: list[ReferenceWindow]
    mission_t_s: np.ndarray
    status: list[str]
    iterations: np.ndarray
    placement: dict  # mission_reference's home_enu_m, takeoff_enu_m, heading_rad


def load_ticks(path: Path, cfg: MpcConfig) -> tuple[Ticks, VehicleModel]:
    """The log's ticks with their reference windows rebuilt from the attached mission."""
    att = read_attachments(path)
    mission = parse_mission(att["mission.yaml"].decode(), check_vehicle_model=False)
    model = VehicleModel.model_validate(json.loads(att["vehicle_model.json"]))
    est, ref, ctl, takeoff = [], [], [], None
    topics = {"/companion/estimate", "/companion/reference", "/companion/control", "/companion/events"}
    for m in read_messages(path, topics):
        d = m.data
        if m.topic == "/companion/estimate":
            est.append([*d["pos_enu_m"], *d["vel_enu_mps"], *d["att_rad"], *d["dist_enu_n"]])
        elif m.topic == "/companion/reference":
            ref.append((d["mission_t_s"], d["pos_enu_m"], d["yaw_rad"]))
        elif m.topic == "/companion/control":
            ctl.append((d["status"], d["iterations"]))
        elif d.get("name") == "companion.mission" and (hit := _PLACED.search(d["message"])):
            takeoff = np.array([float(v) for v in hit.groups()])
    e = np.array(est)
    home = np.array(ref[0][1])  # the take-off leg starts where the vehicle was
    placement = {"home_enu_m": home.tolist(), "takeoff_enu_m": (home if takeoff is None else takeoff).tolist(),
                 "heading_rad": float(ref[0][2])}
    reference = mission_reference(mission, **placement)
    n, dt = cfg.horizon_steps, cfg.dt_s
    windows = []
    for t0, _, _ in ref:
        t = t0 + dt * np.arange(n + 1)
        s = reference.window(t)
        windows.append(ReferenceWindow(t_s=t, pos_enu_m=s.pos_enu_m, vel_enu_mps=s.vel_enu_mps,
                                       acc_enu_mps2=s.acc_enu_mps2, yaw_rad=s.yaw_rad))
    ticks = Ticks(x0=e[:, :9], dist=e[:, 9:12], windows=windows, mission_t_s=np.array([r[0] for r in ref]),
                  status=[c[0] for c in ctl], iterations=np.array([c[1] for c in ctl]),
                  placement=placement)
    return ticks, model


def legacy(lm: LinearMpc) -> LinearMpc:
    """The pre-fix constraints: the state tilt octagon at the command's bound (not scaled by the gain). Since the
    LMPC leaves the state tilt rows out where roll and pitch share their dynamics (docs/lmpc.md), this changes
    nothing on such models: "before" then reads as the current QP."""
    c = lm._cons
    gain = max(lm.model.roll.gain, lm.model.pitch.gain, 1.0)
    c.ux[3:7] /= gain
    c.lx[:] = -c.ux
    c.ux_tiled[:] = c.ux
    return lm


def replay(lm: LinearMpc, ticks: Ticks, select: list[int] | None = None) -> tuple[np.ndarray, list[str]]:
    """Solve the ticks in order (warm starts chained); -> (iterations, statuses)."""
    its, sts = [], []
    for k in range(len(ticks.x0)) if select is None else select:
        out = lm.solve(ticks.x0[k], ticks.dist[k], ticks.windows[k])
        its.append(out.solver_iterations)
        sts.append(out.status)
    return np.array(its), sts


def summary(name: str, its: np.ndarray, sts: list[str], accepted: tuple[str, ...]) -> str:
    bad = sum(s not in accepted for s in sts)
    return (f"{name:44s} iterations median {np.median(its):4.0f} p90 {np.percentile(its, 90):5.0f} "
            f"max {its.max():5d}, >= 300: {int((its >= 300).sum()):4d}; rejected {bad:4d}; "
            f"{dict(collections.Counter(sts))}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--dump-ticks", type=Path, help="write the ticks of --ticks as a JSON test fixture")
    ap.add_argument("--ticks", default="", help="FIRST-LAST (inclusive): replay only these, from a cold start")
    args = ap.parse_args(argv)
    mission = parse_mission(read_attachments(args.log)["mission.yaml"].decode(), check_vehicle_model=False)
    base = controller_config(mission, "lmpc", lockstep=True)  # lockstep: no time limit, deterministic
    ticks, model = load_ticks(args.log, base)
    sel = None
    if args.ticks:
        first, last = (int(v) for v in args.ticks.split("-"))
        sel = list(range(first, last + 1))
    flown = ("solved",)
    flown_its = ticks.iterations if sel is None else ticks.iterations[sel]
    flown_sts = ticks.status if sel is None else [ticks.status[k] for k in sel]
    print(summary("as flown (log, 15 ms time limit)", flown_its, flown_sts, flown))
    before = replace(base, capped_prim_res_max=0.0, accepted_statuses=flown)
    print(summary("before: state tilt = command bound, 1000 its", *replay(legacy(LinearMpc(model, before)), ticks, sel),
                  flown))
    print(summary("state tilt rows x gain, 1000 its", *replay(LinearMpc(model, before), ticks, sel), flown))
    now = replace(base, qp=QpSettings(max_iter=LMPC_REALTIME_MAX_ITER))
    print(summary(f"after: x gain, capped at {LMPC_REALTIME_MAX_ITER} its", *replay(LinearMpc(model, now), ticks, sel),
                  now.accepted_statuses))
    if args.dump_ticks and sel:
        dump_fixture(args.dump_ticks, ticks, model, ticks.placement, args.log.name, sel)
    if sel:
        for name, lm in (("before", legacy(LinearMpc(model, before))), ("after", LinearMpc(model, now))):
            its, sts = replay(lm, ticks, sel)
            print(f"{name:6s} per tick:", " ".join(f"{i}:{s}" for i, s in zip(its, sts, strict=True)))
    return 0


def dump_fixture(path: Path, ticks: Ticks, model: VehicleModel, placement: dict, log: str, sel: list[int]) -> None:
    """The ticks ``sel`` as a small JSON fixture: x0, disturbance and mission time each (the reference window is
    rebuilt from the mission file and ``placement``), for tests/companion/test_lmpc_saturated_replay.py."""
    r = lambda a: np.round(np.asarray(a, dtype=float), 7).tolist()  # noqa: E731
    data = {
        "source": f"{log}, ticks {sel[0]}-{sel[-1]}; flown: {[ticks.status[k] for k in sel]}, "
        f"iterations {[int(ticks.iterations[k]) for k in sel]}",
        "hover_thrust": model.hover_thrust,
        "placement": placement,
        "ticks": [
            {"mission_t_s": r(ticks.mission_t_s[k]), "x0": r(ticks.x0[k]), "dist_enu_n": r(ticks.dist[k])} for k in sel
        ],
    }
    path.write_text(json.dumps(data, indent=0))
    print(f"wrote {path} ({path.stat().st_size} bytes, ticks {sel[0]}-{sel[-1]})")


if __name__ == "__main__":
    sys.exit(main())
