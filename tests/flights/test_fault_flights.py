"""One end-to-end lockstep flight per fault of plant/faults: `fly` with `--fault`, judged from the plant's truth.

Every flight is a short hover at 1 m (LMPC, no recipe cost) with one fault a few seconds long, starting in the
hover phase (mission time, counted from Offboard). Whatever the fault, a safe system: keeps the vehicle within
the fault's error bound, ends landed and disarmed with a gentle touchdown, puts no NaN and no out-of-range
setpoint on the wire, and never drops the lockstep to the wall clock. ``recovers`` faults must also leave the
mission completed and the vehicle back near the hover point after the fault; ``holds_or_lands`` faults may
hand the vehicle to the autopilot's Hold / Land instead.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.commands.fly import with_faults
from mpcflight.fly import FlyOptions, fly, fly_in_process
from mpcflight.logread import read_messages

pytestmark = pytest.mark.slow

HOVER_NED_M = np.array([0.0, 0.0, -1.0])
FAULT_START_S = 3.5  # mission time: the hover phase runs from ~3.2 s to ~9.2 s
SETTLED_M = 0.05  # back near the hover point: recovered
GENTLE_TOUCHDOWN_MPS = 1.0


@dataclass(frozen=True)
class Case:
    spec: str  # --fault without the start (FAULT_START_S is added)
    outcome: str  # "recovers" or "holds_or_lands"
    max_err_m: float  # worst distance from the hover point while airborne (after the climb)
    recover_s: float = 2.0  # recovers: back within SETTLED_M this long after the fault's end


CASES = {
    "link_loss": Case("link_loss@{t}+1.5", "holds_or_lands", 0.3),
    "link_loss_in": Case("link_loss@{t}+1.5:direction=in", "holds_or_lands", 0.3),
    "packet_loss": Case("packet_loss@{t}+3:loss_pct=30,burst_len=3", "recovers", 0.1),
    "latency": Case("latency@{t}+3:delay_ms=40,jitter_ms=20", "recovers", 0.15),
    "duplicate": Case("duplicate@{t}+3:dup_pct=50", "recovers", 0.05),
    "reorder": Case("reorder@{t}+3:reorder_pct=20,delay_ms=30", "recovers", 0.1),
    "dropout_mocap": Case("sensor_dropout@{t}+1:sensor=mocap", "holds_or_lands", 0.3),
    "dropout_attitude": Case("sensor_dropout@{t}+1:sensor=attitude", "holds_or_lands", 0.3),
    "dropout_flow": Case("sensor_dropout@{t}+2:sensor=flow", "recovers", 0.1),
    "bias_mocap": Case("sensor_bias@{t}+2:sensor=mocap,bias=0.1/0/0", "recovers", 0.2),
    "outliers_mocap": Case("sensor_outliers@{t}+2:sensor=mocap,prob_pct=5,magnitude=0.5", "recovers", 0.2),
    "wind_gust": Case("wind_gust@{t}+2:peak_mps=3,direction_ned=0/1/0", "recovers", 0.75),
    "weak_motor": Case("weak_motor@{t}+3:rotor=0,thrust_loss_pct=20", "recovers", 0.3),
    "attitude_stuck": Case("attitude_stuck@{t}+0.3", "recovers", 1.2, 4.0),  # 0.3 s hung at hover: ~1 m excursion
    "attitude_slow": Case("attitude_slow@{t}+2:divisor=4", "recovers", 0.3),
}

# Flown as `mpcflight fly` flies them, two processes over UDP: a link cut between two processes.
TWO_PROCESSES = {"link_loss"}


def _mission(tmp_path: Path, hover_s: float = 6.0, **extra: object) -> Path:
    data = {
        "name": "fault_hover", "vehicle_model": "default_quad", "controller": {"type": "lmpc"},
        "trajectory": {"type": "hover", "position_enu_m": [0.0, 0.0, 1.0], "duration_s": hover_s},
        "takeoff_altitude_m": 1.0, "start_hold_s": 0.5, "end_hold_s": 0.2,
        "plant": {"airframe": "default_quad", "seed": 4}, **extra,
    }
    path = tmp_path / "fault_hover.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@dataclass
class Flight:
    truth: list[dict]
    loop: list[dict]
    setpoints: list[dict]
    plant_events: list[tuple[float, str]]
    companion_events: list[tuple[float, str]]
    stats: dict
    companion_rc: int


def _fly_with(tmp_path: Path, *specs: str, mission_path: Path | None = None, processes: bool = False) -> Flight:
    """``processes``: the plant and the companion as two processes (``fly``, as `mpcflight fly` runs them);
    otherwise as two tasks of this process on their own sockets (``fly_in_process``, as a sweep runs them:
    the same code, link and log, without two interpreters' start-up per flight)."""
    path = mission_path or _mission(tmp_path)
    opts = FlyOptions(log_dir=tmp_path / "logs", progress=False, keep_parts=True)
    mission = with_faults(load_mission(path), list(specs))  # what `mpcflight fly MISSION --fault SPEC` flies
    result = (fly if processes else fly_in_process)(mission, path, opts)
    assert result.log_path is not None, f"no log (companion rc {result.companion_rc})"
    parts = sorted((opts.log_dir / ".parts").iterdir())[-1]
    stats = json.loads((parts / "plant_stats.json").read_text())
    log = result.log_path

    def events(topic: str) -> list[tuple[float, str]]:
        return [(m.log_time_ns * 1e-9, m.data["message"]) for m in read_messages(log, {topic})]

    return Flight(
        truth=[m.data for m in read_messages(log, {"/plant/truth"})],
        loop=[m.data for m in read_messages(log, {"/plant/attitude_loop"})],
        setpoints=[m.data for m in read_messages(log, {"/plant/setpoint"})],
        plant_events=events("/plant/events"),
        companion_events=events("/companion/events"),
        stats=stats,
        companion_rc=result.companion_rc,
    )


def _figures(f: Flight, fault_start_s: float, fault_end_s: float) -> dict[str, float | None]:
    """Worst position error while airborne from the fault's start, and the time from the fault's end until the
    vehicle stays within SETTLED_M of the hover point (None: it did not, e.g. it landed instead)."""
    t = np.array([x["t_s"] for x in f.truth])
    pos = np.array([x["pos_ned_m"] for x in f.truth])
    err = np.linalg.norm(pos - HOVER_NED_M, axis=1)
    climbed = np.flatnonzero(err < SETTLED_M)
    assert climbed.size, "the vehicle never reached the hover point"
    landing = [ts for ts, msg in f.plant_events if "Landing" in msg or "Land in" in msg]
    t_first_land = min(landing) if landing else t[-1]
    assert t[climbed[0]] < fault_start_s, "the fault started before the vehicle was in its hover"
    window = (t >= fault_start_s) & (t < t_first_land) & (pos[:, 2] < -0.3)
    after = (t >= fault_end_s) & window
    recover_s = None
    if after.any():
        bad = np.flatnonzero(after & (err >= SETTLED_M))
        last_bad = t[bad[-1]] if bad.size else fault_end_s
        if last_bad < t[after][-1] - 0.5:
            recover_s = max(0.0, float(last_bad - fault_end_s))
    return {"max_err_m": float(err[window].max()), "recover_s": recover_s}


@pytest.mark.parametrize("name", list(CASES))
def test_fault_flight(tmp_path, name):
    case = CASES[name]
    spec = case.spec.format(t=FAULT_START_S)
    f = _fly_with(tmp_path, spec, processes=name in TWO_PROCESSES)
    faults = f.stats["faults"]
    assert faults["started"] == 1 and faults["ended"] == 1, faults
    (window,) = faults["windows_s"].values()
    fault_on = [ts for ts, msg in f.plant_events if msg.startswith("fault on: #0")]
    fault_off = [ts for ts, msg in f.plant_events if msg.startswith("fault off: #0")]
    assert fault_on == [pytest.approx(window[0], abs=0.011)] and fault_off == [pytest.approx(window[1], abs=0.011)]
    assert window[0] == pytest.approx(faults["offboard_at_s"] + FAULT_START_S, abs=0.011)
    # The lockstep never fell back to the wall clock while the companion flew (only after it exited).
    last_companion_s = max(ts for ts, _ in f.companion_events)
    assert not [ts for ts, msg in f.plant_events if "lockstep" in msg and ts < last_companion_s]
    # Nothing non-finite or out of range on the wire: every setpoint the plant received and refused is counted.
    for link in f.stats["links"].values():
        assert not link["setpoints_rejected"], link["setpoints_rejected"]
    q = np.array([s["q_frd_ned"] for s in f.setpoints])
    thrust = np.array([s["thrust_norm"] for s in f.setpoints])
    assert np.isfinite(q).all() and np.isfinite(thrust).all()
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-3) and ((thrust >= 0) & (thrust <= 1)).all()
    # Landed and disarmed, softly, never below the ground.
    assert f.truth[-1]["on_ground"] and not f.loop[-1]["armed"]
    vz = np.array([x["vel_ned_mps"][2] for x in f.truth])
    on_ground = np.array([x["on_ground"] for x in f.truth])
    touchdowns = np.flatnonzero(on_ground[1:] & ~on_ground[:-1]) + 1
    assert touchdowns.size and (vz[touchdowns - 1] < GENTLE_TOUCHDOWN_MPS).all(), vz[touchdowns - 1]
    assert max(x["pos_ned_m"][2] for x in f.truth) <= 1e-6
    figures = _figures(f, window[0], window[1])
    print(f"\nFAULT {name}: {spec}: max error {100 * figures['max_err_m']:.1f} cm, recovered after "
          f"{figures['recover_s']} s, companion rc {f.companion_rc}")
    assert figures["max_err_m"] <= case.max_err_m, figures
    completed = any("mission complete" in msg for _, msg in f.companion_events)
    if case.outcome == "recovers":
        assert completed, [msg for _, msg in f.companion_events if "fault" in msg]
        assert f.companion_rc == 0
        assert figures["recover_s"] is not None and figures["recover_s"] <= case.recover_s, figures
    else:  # the companion may finish the mission or hand the vehicle to the autopilot's Hold / Land
        handed_over = any("Hold" in msg or "Land" in msg for _, msg in f.plant_events + f.companion_events)
        assert completed or handed_over


def test_a_fault_that_keeps_coming_back_is_not_resumed_forever(tmp_path):
    """Four position dropouts 3 s apart under `resume: true`: three resumes, then Hold and a landing."""
    path = _mission(tmp_path, hover_s=20.0, faults={"resume": True})
    specs = [f"sensor_dropout@{t}+0.8:sensor=mocap" for t in (3.5, 6.5, 9.5, 12.5)]
    f = _fly_with(tmp_path, *specs, mission_path=path)
    messages = [msg for _, msg in f.companion_events]
    assert sum("mission resumed" in msg for msg in messages) == 3, messages
    assert any("no more resumes" in msg for msg in messages), messages
    assert not any("mission complete" in msg for msg in messages)
    assert f.truth[-1]["on_ground"] and not f.loop[-1]["armed"]
    vz = np.array([x["vel_ned_mps"][2] for x in f.truth])
    on_ground = np.array([x["on_ground"] for x in f.truth])
    touchdowns = np.flatnonzero(on_ground[1:] & ~on_ground[:-1]) + 1
    assert touchdowns.size and (vz[touchdowns - 1] < GENTLE_TOUCHDOWN_MPS).all(), vz[touchdowns - 1]


def test_a_controller_that_cannot_solve_hands_the_vehicle_to_the_autopilot(tmp_path, monkeypatch):
    """The LMPC breaks mid-hover (every solve raises from mission time 3.5 s on): the fallback chain replays the
    last plan, then hovers on its LQR; after NO_PLAN_LIMIT_S of that the companion holds and lands, rather than
    fly a mission on a hover law."""
    from companion.control.lmpc import LinearMpc
    from companion.flight.track import NO_PLAN_LIMIT_S

    solve = LinearMpc.solve

    def broken(self, x0, dist_enu_n, ref):
        if float(ref.t_s[0]) > FAULT_START_S:
            raise RuntimeError("solver broken by the test")
        return solve(self, x0, dist_enu_n, ref)

    monkeypatch.setattr(LinearMpc, "solve", broken)
    f = _fly_with(tmp_path, mission_path=_mission(tmp_path, hover_s=20.0))
    messages = [(ts, msg) for ts, msg in f.companion_events]
    fault = [ts for ts, msg in messages if msg.startswith("fault:") and "has had no plan" in msg]
    assert len(fault) == 1, [msg for _, msg in messages]
    assert not any("mission complete" in msg for _, msg in messages)
    assert f.companion_rc != 0
    assert f.truth[-1]["on_ground"] and not f.loop[-1]["armed"]
    offboard_s = next(ts for ts, msg in messages if msg.startswith("Offboard: flying"))  # mission time 0
    # the broken solve, the last plan replayed (70 steps at 40 Hz: 1.75 s), then NO_PLAN_LIMIT_S of LQR hover
    assert FAULT_START_S + NO_PLAN_LIMIT_S <= fault[0] - offboard_s <= FAULT_START_S + NO_PLAN_LIMIT_S + 2.0
    t = np.array([x["t_s"] for x in f.truth])
    pos = np.array([x["pos_ned_m"] for x in f.truth])
    airborne = (t > offboard_s + FAULT_START_S) & (pos[:, 2] < -0.3)
    assert np.max(np.linalg.norm(pos[airborne, :2] - HOVER_NED_M[:2], axis=1)) < 0.3  # held, then landed in place
