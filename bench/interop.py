"""Interop: the companion, unchanged, against real autopilots' SITLs (PX4 SIH, ArduCopter) and against the plant.

Not a test (CI cannot build or run PX4 or ArduPilot): a benchmark that prints one table. For each autopilot it
starts one SITL process inside a private loopback-only network namespace (PX4 and ArduPilot SITL bind every
interface), flies a mission set back to back on that one process with ``mpcflight run`` (the first flight right
after the autopilot boots), then, optionally, kills a companion mid-flight (the autopilot's failsafe must hold
and land) and injects a fault in the companion (its hold must keep altitude, then land). Each flight is scored
from its own MCAP log against the autopilot's position (LOCAL_POSITION_NED), since a real autopilot has no
ground truth to give::

    sudo .venv/bin/python bench/interop.py --px4 ~/.cache/sitl/px4_build \\
        --px4-nolockstep ~/.cache/sitl/px4_build_nolockstep \\
        --arducopter ~/.cache/sitl/ardupilot_build/sitl/bin/arducopter \\
        --ardupilot-defaults ~/.cache/sitl/ardupilot_src/Tools/autotest/default_params/copter.parm \\
        --repeats 5 --failsafe --out logs/interop

    .venv/bin/python bench/interop.py --plant --plant-ardupilot --repeats 1    # the plant's two personalities

Paths also come from the environment: ``MPCFLIGHT_PX4_BUILD``, ``MPCFLIGHT_PX4_NOLOCKSTEP_BUILD``,
``MPCFLIGHT_ARDUCOPTER``, ``MPCFLIGHT_ARDUPILOT_DEFAULTS``. Needs root for ``unshare -n`` / ``nsenter``.
How to build both SITLs: docs/interop.md.

Columns: completed (mission complete, landed, disarmed: ``mpcflight run`` exit 0), faults and EKF divergence
resets the companion logged, tracking RMSE over the track phase against the autopilot's position, the highest
point flown above the mission's highest reference point, and the touchdown speed (fastest descent below
``TOUCHDOWN_BAND_M`` above the take-off height in the final descent).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mpcflight.logread import LogError, read_messages  # noqa: E402

DEFAULT_MISSIONS = ("hover", "lissajous_2", "polygon_agile", "figure_eight")
READY_TIMEOUT_S = 150.0  # ArduCopter SITL sets its EKF origin ~42 s after the first connection
FLIGHT_MARGIN_S = 120.0  # on top of the mission's duration and the readiness wait
TOUCHDOWN_BAND_M = 0.25
KILL_AFTER_TRACK_S = 6.0  # the companion is killed this long into the track phase
FAILSAFE_WATCH_S = 90.0  # the autopilot must have landed and disarmed within this after the kill
FAULT_AT_S = 8.0  # mission time of the injected companion fault
FAULT_FOR_S = 3.0


# ---- a private loopback-only network namespace --------------------------------------------------------------
class NetNamespace:
    """A network namespace with only ``lo``, held by a ``sleep infinity`` started with ``unshare -n``.

    Processes join it with ``nsenter -t <holder> -n``; started from this process, they stay its children (an
    ArduCopter SITL exits when its parent does)."""

    def __init__(self) -> None:
        for tool in ("unshare", "nsenter", "ip"):
            if shutil.which(tool) is None:
                raise RuntimeError(f"{tool} not found (util-linux / iproute2)")
        self.holder = subprocess.Popen(["unshare", "-n", "sleep", "infinity"], start_new_session=True,
                                       stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + 5.0
        while self._ns_of(self.holder.pid) in ("", self._ns_of(os.getpid())):
            if self.holder.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("unshare -n failed (root needed)")
            time.sleep(0.02)
        subprocess.run([*self.prefix(), "ip", "link", "set", "lo", "up"], check=True)
        links = subprocess.run([*self.prefix(), "ip", "-o", "link", "show"], check=True, capture_output=True,
                               text=True).stdout
        names = [line.split(":")[1].strip().split("@")[0] for line in links.splitlines() if line.strip()]
        if names != ["lo"]:
            self.close()
            raise RuntimeError(f"the namespace has interfaces other than lo: {names}")

    @staticmethod
    def _ns_of(pid: int) -> str:
        try:
            return os.readlink(f"/proc/{pid}/ns/net")
        except OSError:
            return ""

    def prefix(self) -> list[str]:
        return ["nsenter", "-t", str(self.holder.pid), "-n"]

    def popen(self, cmd: list[str], **kwargs: Any) -> subprocess.Popen:
        return subprocess.Popen(self.prefix() + cmd, **kwargs)

    def close(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.holder.kill()
        self.holder.wait(timeout=5)


# ---- autopilots ------------------------------------------------------------------------------------------------
@dataclass
class Autopilot:
    name: str
    cmd: list[str]
    url: str
    cwd: Path
    env: dict[str, str] = field(default_factory=dict)


def px4_autopilot(name: str, build: Path) -> Autopilot:
    rootfs = build / "rootfs"
    for stale in rootfs.glob("parameters*.bson"):  # airframe defaults at every start
        stale.unlink()
    env = {"PX4_SYS_AUTOSTART": "10040", "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "sihsim_quadx", "HEADLESS": "1"}
    return Autopilot(name, [str(build / "bin" / "px4"), "-d"], "udpin:127.0.0.1:14540", rootfs, env)


def arducopter_autopilot(binary: Path, defaults: Path, run_dir: Path) -> Autopilot:
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [str(binary), "--model", "quad", "--speedup", "1", "--defaults", str(defaults), "-I0", "-w",
           "--home", "-35.363261,149.165230,584,353"]
    return Autopilot("ArduCopter SITL", cmd, "tcp:127.0.0.1:5760", run_dir)


def plant_autopilot(name: str, run_dir: Path, extra: list[str]) -> Autopilot:
    run_dir.mkdir(parents=True, exist_ok=True)
    url = "tcp:127.0.0.1:5760" if "ardupilot" in extra else "udpin:127.0.0.1:14540"
    return Autopilot(name, [sys.executable, "-m", "plant", *extra], url, REPO)


# ---- scoring one flight from its log ---------------------------------------------------------------------------
@dataclass
class FlightScore:
    autopilot: str
    mission: str
    run: int
    kind: str = "mission"  # mission | kill | fault
    completed: bool = False
    outcome: str = ""
    wall_s: float = 0.0
    faults: int = 0
    ekf_resets: int = 0
    rmse_cm: float = math.nan
    max_err_cm: float = math.nan
    over_top_m: float = math.nan  # highest flown - highest reference (m)
    touchdown_mps: float = math.nan
    hold_alt_dev_m: float = math.nan  # kill / fault: altitude excursion while the autopilot held
    landed: bool = False
    log: str = ""


def _interp(t: np.ndarray, tp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, tp, fp[:, i]) for i in range(fp.shape[1])])


def read_flight(path: Path) -> dict[str, Any]:
    """The arrays the scores need: reference (t, pos, phase), autopilot position/velocity (ENU), events, modes."""
    ref_t, ref_p, ref_phase, pos_t, pos_p, vel_z, events, modes = [], [], [], [], [], [], [], []
    topics = {"/companion/reference", "mavlink/LOCAL_POSITION_NED", "/companion/events", "mavlink/HEARTBEAT"}
    try:
        for m in read_messages(path, topics):
            t = m.log_time_ns * 1e-9
            d = m.data
            if m.topic == "/companion/reference":
                ref_t.append(t)
                ref_p.append(d["pos_enu_m"])
                ref_phase.append(d["phase"])
            elif m.topic == "mavlink/LOCAL_POSITION_NED":
                pos_t.append(d.get("time_boot_ms", m.log_time_ns * 1e-6) * 1e-3)
                pos_p.append((d["y"], d["x"], -d["z"]))
                vel_z.append(-d["vz"])
            elif m.topic == "/companion/events":
                events.append((t, str(d.get("name", "")), str(d.get("message", ""))))
            else:
                modes.append((t, int(d.get("custom_mode", 0)), int(d.get("base_mode", 0))))
    except (LogError, OSError) as exc:
        events.append((math.nan, "interop", f"log unreadable: {exc}"))
    order = np.argsort(pos_t) if pos_t else np.array([], dtype=int)
    return {
        "ref_t": np.asarray(ref_t), "ref_p": np.asarray(ref_p).reshape(-1, 3), "ref_phase": np.asarray(ref_phase),
        "pos_t": np.asarray(pos_t)[order], "pos_p": np.asarray(pos_p).reshape(-1, 3)[order],
        "vel_up": np.asarray(vel_z)[order], "events": events, "modes": modes,
    }


def score_flight(score: FlightScore, path: Path) -> FlightScore:
    f = read_flight(path)
    score.log = str(path)
    events = f["events"]
    score.faults = sum(1 for _, name, msg in events if name == "companion.fault" and msg.startswith("fault:"))
    score.ekf_resets = sum(1 for _, name, msg in events if name == "companion.ekf" and "EKF reset" in msg)
    pos_t, pos_p, vel_up = f["pos_t"], f["pos_p"], f["vel_up"]
    if len(pos_t) < 2:
        return score
    ground_z = float(pos_p[0, 2])  # at rest before the take-off
    track = f["ref_phase"] == "track"
    if track.any():
        t = f["ref_t"][track]
        inside = (t >= pos_t[0]) & (t <= pos_t[-1])
        if inside.any():
            err = np.linalg.norm(_interp(t[inside], pos_t, pos_p) - f["ref_p"][track][inside], axis=1)
            score.rmse_cm = 100.0 * float(np.sqrt(np.mean(err**2)))
            score.max_err_cm = 100.0 * float(err.max())
    if len(f["ref_p"]):
        score.over_top_m = float(pos_p[:, 2].max() - f["ref_p"][:, 2].max())
    top = int(np.argmax(pos_p[:, 2]))
    height = pos_p[top:, 2] - ground_z
    low = height < TOUCHDOWN_BAND_M
    if low.any() and pos_p[top, 2] - ground_z > TOUCHDOWN_BAND_M:
        score.touchdown_mps = float(max(0.0, -vel_up[top:][low].min()))
    return score


def hold_excursion(path: Path, t_from_s: float) -> float:
    """Largest altitude change from ``t_from_s`` until the autopilot starts landing (or the log ends)."""
    f = read_flight(path)
    pos_t, pos_p = f["pos_t"], f["pos_p"]
    after = pos_t >= t_from_s
    if not after.any():
        return math.nan
    z = pos_p[after, 2]
    t = pos_t[after]
    land_t = [tt for tt, name, msg in f["events"] if name == "companion.fault" and "landing" in msg and tt >= t_from_s]
    if land_t:
        z = z[t < land_t[0]] if (t < land_t[0]).any() else z[:1]
    return float(np.max(np.abs(z - z[0])))


# ---- the worker: inside the namespace -------------------------------------------------------------------------
def companion_cmd(mission: Path, url: str, log: Path, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "mpcflight", "run", str(mission), "--url", url, "--log", str(log), "--no-progress",
            "--ready-timeout", str(READY_TIMEOUT_S), *extra]


def mission_duration_s(mission: Path) -> float:
    from companion.mission.reference import mission_reference
    from companion.mission.schema import load_mission

    return float(mission_reference(load_mission(mission)).duration_s)


def fly_one(ap_name: str, url: str, mission: Path, run: int, out: Path, kind: str = "mission",
            extra: list[str] | None = None) -> FlightScore:
    log = out / f"{mission.stem}-{kind}-{run}.mcap"
    log.unlink(missing_ok=True)
    score = FlightScore(ap_name, mission.stem, run, kind)
    timeout_s = READY_TIMEOUT_S + mission_duration_s(mission) + FLIGHT_MARGIN_S
    t0 = time.monotonic()
    with open(out / f"{log.stem}.stderr", "w") as err:
        proc = subprocess.Popen(companion_cmd(mission, url, log, extra or []), cwd=REPO, stdout=err,
                                stderr=subprocess.STDOUT)
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)  # the companion holds and lands on Ctrl-C
            try:
                rc = proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
    score.wall_s = time.monotonic() - t0
    text = (out / f"{log.stem}.stderr").read_text(errors="replace")
    outcome = [line for line in text.splitlines() if line.startswith("companion: ")]
    score.outcome = outcome[-1].removeprefix("companion: ") if outcome else f"rc {rc}"
    score.completed = rc == 0
    score_flight(score, log)
    return score


def _track_started(log: Path) -> float | None:
    """The autopilot-clock time the track phase started, read from a log still being written."""
    try:
        for m in read_messages(log, {"/companion/reference"}):
            if m.data.get("phase") == "track":
                return m.log_time_ns * 1e-9
    except (LogError, OSError, ValueError):
        return None
    return None


def watch_failsafe(url: str, timeout_s: float) -> tuple[bool, list[tuple[float, float, float]], str]:
    """After the companion died: the autopilot's own failsafe must land and disarm. Returns (disarmed,
    [(t_s, up_m, v_up_mps)], modes seen)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(url, source_system=250, source_component=191)
    samples: list[tuple[float, float, float]] = []
    modes: list[str] = []
    deadline = time.monotonic() + timeout_s
    disarmed = False
    armed_seen = False
    asked = 0.0
    try:
        while time.monotonic() < deadline:
            if time.monotonic() - asked > 2.0 and conn.target_system:
                asked = time.monotonic()  # a new TCP client on ArduPilot starts with no streams
                conn.mav.command_long_send(conn.target_system, 1, 511, 0, 32, 20000, 0, 0, 0, 0, 0)
            msg = conn.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED"], blocking=True, timeout=1.0)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT":
                if msg.get_srcComponent() != 1 or msg.type == 6:
                    continue
                armed = bool(msg.base_mode & 128)
                mode = mavutil.mode_string_v10(msg)
                if not modes or modes[-1] != mode:
                    modes.append(mode)
                armed_seen |= armed
                if armed_seen and not armed:
                    disarmed = True
                    break
            else:
                samples.append((msg.time_boot_ms * 1e-3, -msg.z, -msg.vz))
    finally:
        conn.close()
    return disarmed, samples, " > ".join(modes)


def kill_test(ap_name: str, url: str, mission: Path, out: Path) -> FlightScore:
    """Kill the companion (SIGKILL) mid-track; the autopilot's failsafe must hold, land and disarm."""
    log = out / f"{mission.stem}-kill.mcap"
    log.unlink(missing_ok=True)
    score = FlightScore(ap_name, mission.stem, 0, "kill")
    t0 = time.monotonic()
    with open(out / "kill.stderr", "w") as err:
        proc = subprocess.Popen(companion_cmd(mission, url, log, []), cwd=REPO, stdout=err, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + READY_TIMEOUT_S + 60.0
        started = None
        while started is None and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(1.0)
            started = _track_started(log)
        if started is None:
            proc.kill()
            proc.wait()
            score.outcome = "the track phase never started"
            return score
        time.sleep(KILL_AFTER_TRACK_S)
        proc.kill()
        proc.wait()
    disarmed, samples, modes = watch_failsafe(url, FAILSAFE_WATCH_S)
    score.wall_s = time.monotonic() - t0
    score.landed = disarmed
    score.completed = disarmed
    score.outcome = f"killed; autopilot: {modes or 'no heartbeat'}" + ("; disarmed" if disarmed else "")
    score_flight(score, log)
    if samples:
        up = np.array([s[1] for s in samples])
        v_up = np.array([s[2] for s in samples])
        top = int(np.argmax(up))
        ground = float(np.min(up))
        low = (up[top:] - ground) < TOUCHDOWN_BAND_M
        score.touchdown_mps = float(max(0.0, -v_up[top:][low].min())) if low.any() else math.nan
        # the hold: the first seconds after the kill, before any descent the failsafe commands
        first = up[: max(1, min(len(up), 50))]
        score.hold_alt_dev_m = float(np.max(np.abs(first - first[0])))
    return score


def fault_test(ap_name: str, url: str, mission: Path, out: Path) -> FlightScore:
    """A fault inside the companion (its position input goes stale): safe hover, the autopilot's Hold, Land."""
    spec = f"stale@{FAULT_AT_S:g}+{FAULT_FOR_S:g}"
    score = fly_one(ap_name, url, mission, 0, out, kind="fault", extra=["--inject-fault", spec])
    f = read_flight(Path(score.log))
    t_fault = [t for t, name, msg in f["events"] if name == "companion.fault" and msg.startswith("fault:")]
    if t_fault:
        score.hold_alt_dev_m = hold_excursion(Path(score.log), t_fault[0])
    score.landed = "landed and disarmed" in score.outcome
    score.completed = score.landed and bool(t_fault)
    return score


def worker(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    missions = [REPO / "missions" / f"{m}.yaml" for m in args.missions.split(",")]
    results: list[FlightScore] = []
    for run in range(1, args.repeats + 1):
        for mission in missions:
            s = fly_one(args.name, args.url, mission, run, out)
            results.append(s)
            print(json.dumps(asdict(s)), flush=True)
    if args.failsafe:
        for test in (kill_test, fault_test):
            s = test(args.name, args.url, REPO / "missions" / "hover_long.yaml"
                     if (REPO / "missions" / "hover_long.yaml").exists() else missions[0], out)
            results.append(s)
            print(json.dumps(asdict(s)), flush=True)
    (out / "scores.json").write_text(json.dumps([asdict(s) for s in results], indent=1))
    return 0


# ---- the driver: outside ----------------------------------------------------------------------------------------
def run_autopilot(ap: Autopilot, args: argparse.Namespace, out: Path) -> list[dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    ns = NetNamespace()
    sitl_log = open(out / "autopilot.log", "w")  # noqa: SIM115 (open for the autopilot's whole life)
    sitl = ns.popen(ap.cmd, cwd=ap.cwd, env={**os.environ, **ap.env}, stdout=sitl_log, stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL)
    print(f"{ap.name}: started (pid {sitl.pid}, namespace {ns.holder.pid}), logs in {out}", file=sys.stderr)
    work: subprocess.Popen | None = None
    try:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--name", ap.name, "--url", ap.url,
               "--out", str(out), "--missions", args.missions, "--repeats", str(args.repeats)]
        if args.failsafe:
            cmd.append("--failsafe")
        rows = []
        work = ns.popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True, start_new_session=True)
        assert work.stdout is not None
        threading.Thread(target=_stop_worker_if_autopilot_dies, args=(ap.name, sitl, work), daemon=True).start()
        for line in work.stdout:
            with contextlib.suppress(json.JSONDecodeError):
                row = json.loads(line)
                rows.append(row)
                print(format_row(row), file=sys.stderr, flush=True)
        work.wait()
        if sitl.poll() is not None:
            print(f"{ap.name}: the autopilot exited with {sitl.returncode} during the runs", file=sys.stderr)
        return rows
    finally:
        if work is not None and work.poll() is None:  # interrupted: the worker's companion holds and lands first
            with contextlib.suppress(ProcessLookupError):
                os.killpg(work.pid, signal.SIGINT)
            try:
                work.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(work.pid, signal.SIGKILL)
                work.wait()
        with contextlib.suppress(ProcessLookupError):
            sitl.send_signal(signal.SIGTERM)
        try:
            sitl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sitl.kill()
            sitl.wait()
        sitl_log.close()
        ns.close()


def _stop_worker_if_autopilot_dies(name: str, sitl: subprocess.Popen, work: subprocess.Popen) -> None:
    """An autopilot that exits (PX4 refuses a second instance 0 on one machine: "PX4 server already running")
    ends its flights at once, instead of each waiting out its heartbeat timeout."""
    while work.poll() is None:
        if sitl.poll() is not None:
            print(f"{name}: the autopilot exited ({sitl.returncode}): stopping its flights", file=sys.stderr)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(work.pid, signal.SIGINT)
            return
        time.sleep(1.0)


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def format_row(r: dict[str, Any]) -> str:
    return (f"| {r['autopilot']} | {r['mission']} | {r['kind']} {r['run']} | {'yes' if r['completed'] else 'NO'} | "
            f"{r['faults']} | {r['ekf_resets']} | {_f(r['rmse_cm'], '.2f')} | {_f(r['max_err_cm'], '.1f')} | "
            f"{_f(r['over_top_m'], '+.2f')} | {_f(r['touchdown_mps'], '.2f')} | {_f(r['hold_alt_dev_m'], '.2f')} | "
            f"{r['outcome']} |")


HEADER = ("| autopilot | mission | flight | completed | faults | EKF resets | RMSE cm | max err cm | over top m | "
          "touchdown m/s | hold dev m | outcome |\n|---|---|---|---|---|---|---|---|---|---|---|---|")


def summary_rows(rows: list[dict[str, Any]]) -> list[str]:
    """Per autopilot and mission: completed n/N, faults, resets, RMSE mean and worst, worst over-top, touchdown."""
    out = ["| autopilot | mission | completed | faults | EKF resets | RMSE cm mean / worst | over top m worst | "
           "touchdown m/s worst |", "|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["autopilot"], r["mission"]) for r in rows if r["kind"] == "mission"})
    for ap, mission in keys:
        sel = [r for r in rows if r["kind"] == "mission" and r["autopilot"] == ap and r["mission"] == mission]
        rmse = [r["rmse_cm"] for r in sel if r["rmse_cm"] is not None and math.isfinite(r["rmse_cm"])]
        over = [r["over_top_m"] for r in sel if r["over_top_m"] is not None and math.isfinite(r["over_top_m"])]
        td = [r["touchdown_mps"] for r in sel if r["touchdown_mps"] is not None and math.isfinite(r["touchdown_mps"])]
        nan = math.nan
        out.append(f"| {ap} | {mission} | {sum(r['completed'] for r in sel)}/{len(sel)} | "
                   f"{sum(r['faults'] for r in sel)} | {sum(r['ekf_resets'] for r in sel)} | "
                   f"{_f(float(np.mean(rmse)) if rmse else nan, '.2f')} / {_f(max(rmse) if rmse else nan, '.2f')} | "
                   f"{_f(max(over) if over else nan, '+.2f')} | {_f(max(td) if td else nan, '.2f')} |")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    env = os.environ.get
    p.add_argument("--px4", type=Path, default=env("MPCFLIGHT_PX4_BUILD"), help="PX4 build folder (px4_sitl_default)")
    p.add_argument("--px4-nolockstep", type=Path, default=env("MPCFLIGHT_PX4_NOLOCKSTEP_BUILD"),
                   help="PX4 build folder (px4_sitl_nolockstep)")
    p.add_argument("--arducopter", type=Path, default=env("MPCFLIGHT_ARDUCOPTER"), help="arducopter SITL binary")
    p.add_argument("--ardupilot-defaults", type=Path, default=env("MPCFLIGHT_ARDUPILOT_DEFAULTS"),
                   help="ArduPilot's Tools/autotest/default_params/copter.parm")
    p.add_argument("--plant", action="store_true", help="also the plant (PX4 personality, real time)")
    p.add_argument("--plant-ardupilot", action="store_true", help="also the plant's ArduCopter personality")
    p.add_argument("--plant-args", default="", help="extra arguments for python -m plant (e.g. a conditions file)")
    p.add_argument("--missions", default=",".join(DEFAULT_MISSIONS), help="comma-separated names in missions/")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--failsafe", action="store_true", help="also kill a companion mid-flight and inject a fault")
    p.add_argument("--out", type=Path, default=REPO / "logs" / "interop")
    p.add_argument("--only", help="comma-separated autopilot keys: px4, px4-nolockstep, arducopter, plant, "
                                  "plant-ardupilot")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--name", help=argparse.SUPPRESS)
    p.add_argument("--url", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    # SIGTERM unwinds like Ctrl-C: the autopilots, their namespaces and the companions are stopped (finally)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    if args.worker:
        return worker(args)
    aps: list[tuple[str, Autopilot]] = []
    if args.px4:
        aps.append(("px4", px4_autopilot("PX4 SIH (lockstep)", args.px4)))
    if args.px4_nolockstep:
        aps.append(("px4-nolockstep", px4_autopilot("PX4 SIH (nolockstep)", args.px4_nolockstep)))
    if args.arducopter:
        if not args.ardupilot_defaults:
            p.error("--arducopter needs --ardupilot-defaults (Tools/autotest/default_params/copter.parm)")
        aps.append(("arducopter", arducopter_autopilot(args.arducopter, args.ardupilot_defaults,
                                                       args.out / "arducopter_run")))
    extra = args.plant_args.split()
    if args.plant:
        aps.append(("plant", plant_autopilot("plant (PX4)", args.out / "plant_run", extra)))
    if args.plant_ardupilot:
        aps.append(("plant-ardupilot", plant_autopilot("plant (ArduCopter)", args.out / "plant_ap_run",
                                                       ["--autopilot", "ardupilot", *extra])))
    if args.only:
        keep = set(args.only.split(","))
        aps = [(k, a) for k, a in aps if k in keep]
    if not aps:
        p.error("no autopilot: give --px4, --px4-nolockstep, --arducopter, --plant or --plant-ardupilot")
    rows: list[dict[str, Any]] = []
    for key, ap in aps:
        rows += run_autopilot(ap, args, args.out / key)
    (args.out / "scores.json").write_text(json.dumps(rows, indent=1))
    print(HEADER)
    for r in rows:
        print(format_row(r))
    print()
    print("\n".join(summary_rows(rows)))
    return 0 if rows and all(r["completed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
