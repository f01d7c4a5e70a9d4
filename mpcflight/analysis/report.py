"""The flight report: one self-contained HTML page (figures inlined as PNG) from the same pass as the summary.

Figures: 3D and XY path of truth, estimate and reference; per-axis position and velocity with the mission
phases shaded; attitude and thrust setpoints against the response; tracking error over time; solve-time
histogram with the deadline; disturbance estimate against the true aerodynamic force; measurement residuals
of the EKF (position measurement minus the estimate propagated to its instant: what the filter's innovations
are before the gain); motor commands with the mixer's saturation.

Time series are decimated on the fly (every other point dropped when a buffer fills), so a long log makes
a report in bounded memory; the numbers in the tables come from the full-rate summary.
"""

from __future__ import annotations

import base64
import contextlib
import html
import io
import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from flightcore.frames import euler_zyx_from_wxyz, ned_to_enu, quat_frd_ned_to_flu_enu
from mpcflight.analysis.plots import subplots
from mpcflight.analysis.summary import (
    ATTITUDE_LOOP_TOPIC,
    CONTROL_TOPIC,
    ESTIMATE_TOPIC,
    REFERENCE_TOPIC,
    TRUTH_TOPIC,
    FlightSummary,
    SummaryObserver,
    format_summary,
)
from mpcflight.analysis.tables import COLUMNS, fmt_value, run_row
from mpcflight.identify.model_fit import report_lines
from mpcflight.logread import LogMessage

__all__ = ["ReportSeries", "write_report"]

MAX_POINTS = 6000
MEASUREMENT_TOPIC = "mavlink/LOCAL_POSITION_NED"
PHASE_COLOURS = {"takeoff": "#fde2c8", "start_hold": "#e3ecf9", "track": "#e4f4e1", "end_hold": "#e3ecf9",
                 "land": "#f6dede"}


class _Series:
    """(t, values) with at most ``max_points`` kept: when full, every other point goes and the stride doubles."""

    def __init__(self, width: int, max_points: int = MAX_POINTS) -> None:
        self.width = width
        self.max_points = max_points
        self.t: list[float] = []
        self.v: list[tuple[float, ...]] = []
        self._stride = 1
        self._seen = 0

    def add(self, t: float, values: Any) -> None:
        self._seen += 1
        if (self._seen - 1) % self._stride:
            return
        self.t.append(float(t))
        self.v.append(tuple(float(x) if x is not None else math.nan for x in np.ravel(values)))
        if len(self.t) >= self.max_points:
            self.t, self.v = self.t[::2], self.v[::2]
            self._stride *= 2

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.t), np.asarray(self.v, dtype=float).reshape(len(self.t), self.width)

    def __len__(self) -> int:
        return len(self.t)


_SOLVE_BINS_S = np.logspace(-6, 0, 241)  # 1 us .. 1 s, 40 bins per decade


class ReportSeries(SummaryObserver):
    """What the report draws, gathered while summarize() reads the log."""

    _TOPICS = frozenset({TRUTH_TOPIC, REFERENCE_TOPIC, ESTIMATE_TOPIC, CONTROL_TOPIC, ATTITUDE_LOOP_TOPIC,
                         MEASUREMENT_TOPIC})

    def __init__(self) -> None:
        self.truth_pos = _Series(3)
        self.truth_vel = _Series(3)
        self.truth_att = _Series(3)
        self.truth_thrust = _Series(1)
        self.truth_aero = _Series(3)
        self.ref_pos = _Series(3)
        self.ref_vel = _Series(3)
        self.est_pos = _Series(3)
        self.est_dist = _Series(3)
        self.cmd_att = _Series(3)
        self.cmd_thrust = _Series(1)
        self.track_error = _Series(4)  # e_x, e_y, e_z, |e|
        self.residual = _Series(3)
        self.motors = _Series(8)
        self.saturated = _Series(1)
        self.solve_hist = np.zeros(len(_SOLVE_BINS_S) + 1, dtype=np.int64)
        self.phases: list[tuple[float, str]] = []
        self._last_est: tuple[float, np.ndarray, np.ndarray] | None = None
        self.n_motors = 0

    def wants(self, topic: str) -> bool:
        return topic in self._TOPICS

    def add(self, msg: LogMessage) -> None:
        d, topic = msg.data, msg.topic
        t = d.get("t_s") if isinstance(d.get("t_s"), int | float) else msg.log_time_ns * 1e-9
        # the summary already named malformed fields; a figure just skips the sample
        with contextlib.suppress(TypeError, ValueError, KeyError, IndexError):
            self._add(topic, float(t), d)

    def _add(self, topic: str, t: float, d: dict[str, Any]) -> None:
        if topic == TRUTH_TOPIC:
            self.truth_pos.add(t, ned_to_enu(np.asarray(d["pos_ned_m"], dtype=float)))
            self.truth_vel.add(t, ned_to_enu(np.asarray(d["vel_ned_mps"], dtype=float)))
            q = quat_frd_ned_to_flu_enu(np.asarray(d["q_frd_ned"], dtype=float))
            self.truth_att.add(t, euler_zyx_from_wxyz(q))
            if "thrust_n" in d:
                self.truth_thrust.add(t, [d["thrust_n"]])
            if "aero_force_ned_n" in d:
                self.truth_aero.add(t, ned_to_enu(np.asarray(d["aero_force_ned_n"], dtype=float)))
        elif topic == REFERENCE_TOPIC:
            self.ref_pos.add(t, d["pos_enu_m"])
            self.ref_vel.add(t, d["vel_enu_mps"])
            phase = str(d.get("phase", ""))
            if not self.phases or self.phases[-1][1] != phase:
                self.phases.append((t, phase))
        elif topic == ESTIMATE_TOPIC:
            p, v = np.asarray(d["pos_enu_m"], dtype=float), np.asarray(d["vel_enu_mps"], dtype=float)
            self.est_pos.add(t, p)
            self.est_dist.add(t, d["dist_enu_n"])
            self._last_est = (t, p, v)
        elif topic == CONTROL_TOPIC:
            self.cmd_att.add(t, d["att_cmd_rad"])
            self.cmd_thrust.add(t, [d["thrust_n"]])
            solve = d.get("solve_time_s")
            if isinstance(solve, int | float) and solve >= 0:
                self.solve_hist[int(np.searchsorted(_SOLVE_BINS_S, solve))] += 1
        elif topic == ATTITUDE_LOOP_TOPIC:
            motors = [float(m) for m in d["motor_cmd"]][:8]
            self.n_motors = max(self.n_motors, len(motors))
            self.motors.add(t, motors + [math.nan] * (8 - len(motors)))
            self.saturated.add(t, [1.0 if d.get("saturated") else 0.0])
        elif topic == MEASUREMENT_TOPIC and self._last_est is not None:
            t_z = float(d["time_boot_ms"]) * 1e-3
            z = ned_to_enu(np.array([d["x"], d["y"], d["z"]], dtype=float))
            t_e, p_e, v_e = self._last_est
            self.residual.add(t_z, z - (p_e + v_e * (t_z - t_e)))

    def paired(self, tag: str, t_s: float, payload: Any, truth: np.ndarray) -> None:
        if tag == "track" or tag == "hold":
            p_ref = payload[0] if tag == "track" else payload
            e = truth[:3] - p_ref
            self.track_error.add(t_s, [*e, float(np.linalg.norm(e))])


# --------------------------------------------------------------------------------------------- figures


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=96, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode()


def _shade(ax: Any, phases: list[tuple[float, str]], t_end: float, modes: tuple[Any, ...] = ()) -> None:
    """Mission phases as background colours (until the last reference sample), autopilot modes as lines."""
    for i, (t0, phase) in enumerate(phases):
        t1 = phases[i + 1][0] if i + 1 < len(phases) else t_end
        ax.axvspan(t0, t1, color=PHASE_COLOURS.get(phase, "#f0f0f0"), alpha=0.6, lw=0, zorder=0)
    for m in modes:
        ax.axvline(m.t_s, color="0.5", lw=0.6, ls=":", zorder=0)
        ax.text(m.t_s, 1.0, f" {m.mode}{'' if m.armed else ' (disarmed)'}", transform=ax.get_xaxis_transform(),
                fontsize=6, color="0.4", va="top", rotation=90)


def _phase_legend(fig: Any, phases: list[tuple[float, str]]) -> None:
    seen = list(dict.fromkeys(p for _, p in phases))
    if seen:
        fig.legend(handles=[Patch(color=PHASE_COLOURS.get(p, "#f0f0f0"), label=p) for p in seen],
                   loc="upper center", ncol=len(seen), frameon=False, bbox_to_anchor=(0.5, 1.02))


def _figures(s: ReportSeries, summary: FlightSummary) -> list[tuple[str, str]]:

    out: list[tuple[str, str]] = []
    t_end = s.ref_pos.t[-1] if len(s.ref_pos) else 1.0  # the phases end with the reference
    modes = summary.mode_changes
    tp, pp = s.truth_pos.arrays()
    tr, pr = s.ref_pos.arrays()
    te, pe = s.est_pos.arrays()

    if len(tp) or len(tr):
        fig = Figure(figsize=(13, 5.5))
        ax3 = fig.add_subplot(1, 2, 1, projection="3d")
        ax2 = fig.add_subplot(1, 2, 2)
        for (t, p), label, style in (((tr, pr), "reference", dict(color="tab:blue", ls="--", lw=1.2)),
                                     ((tp, pp), "truth", dict(color="k", lw=1.0)),
                                     ((te, pe), "estimate", dict(color="tab:orange", lw=0.8, alpha=0.8))):
            if len(t):
                ax3.plot(p[:, 0], p[:, 1], p[:, 2], label=label, **style)
                ax2.plot(p[:, 0], p[:, 1], label=label, **style)
        ax3.set_xlabel("east [m]"), ax3.set_ylabel("north [m]"), ax3.set_zlabel("up [m]")
        ax2.set_xlabel("east [m]"), ax2.set_ylabel("north [m]"), ax2.set_aspect("equal", adjustable="datalim")
        ax2.grid(alpha=0.3), ax2.legend(loc="best")
        ax3.set_title("path (ENU)"), ax2.set_title("path, top view")
        out.append(("Path: truth, estimate and reference", _png(fig)))

    tv, vv = s.truth_vel.arrays()
    trv, vr = s.ref_vel.arrays()
    fig, axes = subplots(3, 2, figsize=(13, 8), sharex=True)
    for k, axis in enumerate("xyz"):
        for col, (truth, ref, unit) in enumerate((((tp, pp), (tr, pr), "m"), ((tv, vv), (trv, vr), "m/s"))):
            ax = axes[k, col]
            _shade(ax, s.phases, t_end, modes if k == 0 else ())
            if len(ref[0]):
                ax.plot(ref[0], ref[1][:, k], "--", color="tab:blue", lw=1.0, label="reference")
            if len(truth[0]):
                ax.plot(truth[0], truth[1][:, k], color="k", lw=0.8, label="truth")
            if col == 0 and len(te):
                ax.plot(te, pe[:, k], color="tab:orange", lw=0.6, alpha=0.8, label="estimate")
            ax.set_ylabel(f"{'pv'[col]}_{axis} [{unit}]")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[2, 0].set_xlabel("t [s]"), axes[2, 1].set_xlabel("t [s]")
    _phase_legend(fig, s.phases)
    out.append(("Position and velocity per axis (ENU), mission phases shaded", _png(fig)))

    fig, axes = subplots(4, 1, figsize=(13, 8.5), sharex=True)
    tc, ac = s.cmd_att.arrays()
    ta, aa = s.truth_att.arrays()
    for k, name in enumerate(("roll", "pitch", "yaw")):
        ax = axes[k]
        _shade(ax, s.phases, t_end, modes if k == 0 else ())
        if len(tc):
            ax.plot(tc, np.degrees(ac[:, k]), color="tab:red", lw=0.9, label="setpoint")
        if len(ta):
            ax.plot(ta, np.degrees(np.unwrap(aa[:, k]) if k == 2 else aa[:, k]), color="k", lw=0.7, label="truth")
        ax.set_ylabel(f"{name} [deg]"), ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    tt, ft = s.cmd_thrust.arrays()
    tth, fth = s.truth_thrust.arrays()
    _shade(axes[3], s.phases, t_end)
    if len(tt):
        axes[3].plot(tt, ft[:, 0], color="tab:red", lw=0.9, label="setpoint")
    if len(tth):
        axes[3].plot(tth, fth[:, 0], color="k", lw=0.7, label="rotor thrust (truth)")
    axes[3].set_ylabel("thrust [N]"), axes[3].set_xlabel("t [s]"), axes[3].grid(alpha=0.3)
    axes[3].legend(loc="best", fontsize=8)
    out.append(("Attitude and thrust: setpoints against the response (ENU Euler)", _png(fig)))

    tk, ek = s.track_error.arrays()
    if len(tk):
        fig, ax = subplots(figsize=(13, 3.8))
        _shade(ax, s.phases, t_end)
        for k, axis in enumerate("xyz"):
            ax.plot(tk, 100 * ek[:, k], lw=0.7, label=f"e_{axis}")
        ax.plot(tk, 100 * ek[:, 3], color="k", lw=1.0, label="|e|")
        ax.set_ylabel("p_true - p_ref [cm]"), ax.set_xlabel("t [s]"), ax.grid(alpha=0.3), ax.legend(ncol=4)
        out.append(("Tracking error over the hold and track phases", _png(fig)))

    if s.solve_hist.sum():
        fig, ax = subplots(figsize=(13, 3.8))
        edges = np.concatenate([[_SOLVE_BINS_S[0] / 1.06], _SOLVE_BINS_S]) * 1e3
        used = np.flatnonzero(s.solve_hist[:-1])
        lo, hi = max(0, used.min() - 2), min(len(edges) - 2, used.max() + 3)
        ax.stairs(s.solve_hist[lo : hi + 1], edges[lo : hi + 2], fill=True, color="tab:purple", alpha=0.7)
        ax.set_xscale("log")
        if summary.control_period_s:
            ax.axvline(summary.control_period_s * 1e3, color="tab:red", lw=1.5, label="deadline (control period)")
            ax.legend()
        ax.set_xlabel("solve time [ms]"), ax.set_ylabel("ticks"), ax.grid(alpha=0.3)
        out.append(("Solver time histogram", _png(fig)))

    td, dd = s.est_dist.arrays()
    tw, fw = s.truth_aero.arrays()
    if len(td):
        fig, axes = subplots(3, 1, figsize=(13, 6.5), sharex=True)
        drag = summary.model_drag_n_per_mps
        unmodelled = fw + np.asarray(drag) * vv if (drag is not None and len(tw) == len(tv)) else None
        for k, axis in enumerate("xyz"):
            _shade(axes[k], s.phases, t_end)
            axes[k].plot(td, dd[:, k], color="tab:orange", lw=0.8, label="EKF disturbance")
            if len(tw):
                axes[k].plot(tw, fw[:, k], color="0.6", lw=0.7, label="true aerodynamic force")
            if unmodelled is not None:
                axes[k].plot(tw, unmodelled[:, k], color="k", lw=0.8,
                             label="truth the EKF should see: aero force + the model's drag")
            axes[k].set_ylabel(f"F_{axis} [N]"), axes[k].grid(alpha=0.3)
        axes[0].legend(loc="best", fontsize=8), axes[2].set_xlabel("t [s]")
        out.append(("Disturbance estimate against the true aerodynamic (wind and drag) force, ENU", _png(fig)))

    tz, rz = s.residual.arrays()
    if len(tz):
        fig, ax = subplots(figsize=(13, 3.8))
        for k, axis in enumerate("xyz"):
            ax.plot(tz, 1e3 * rz[:, k], lw=0.6, label=f"{axis}")
        ax.set_ylabel("z - estimate [mm]"), ax.set_xlabel("t [s]"), ax.grid(alpha=0.3), ax.legend(ncol=3)
        out.append(("EKF position residuals (measurement minus the estimate propagated to its instant)", _png(fig)))

    tm, mm = s.motors.arrays()
    if len(tm):
        fig, ax = subplots(figsize=(13, 3.8))
        tsat, sat = s.saturated.arrays()
        ax.fill_between(tsat, 0, 1, where=sat[:, 0] > 0.5, color="tab:red", alpha=0.25, step="mid",
                        label="mixer saturated", transform=ax.get_xaxis_transform())
        for k in range(s.n_motors):
            ax.plot(tm, mm[:, k], lw=0.6, label=f"motor {k + 1}")
        ax.set_ylabel("motor command [0..1]"), ax.set_xlabel("t [s]"), ax.grid(alpha=0.3)
        ax.legend(ncol=s.n_motors + 1, fontsize=8)
        out.append(("Actuators: motor commands and saturation", _png(fig)))
    return out


def _metrics_table(summary: FlightSummary) -> str:
    row = run_row(summary)
    cells = [f"<tr><th>{html.escape(h)}{f' [{u}]' if u else ''}</th><td>{html.escape(fmt_value(row.get(k)))}</td></tr>"
             for k, h, u in COLUMNS if row.get(k) is not None]
    return "<table class='metrics'>" + "".join(cells) + "</table>"


def _identification_section(ident: Any) -> list[str]:
    """``mpcflight identify`` on this log: its table and each fit's measured against modelled response."""

    body = ["<h2>Identification (mpcflight identify on this log)</h2>",
            "<pre>" + html.escape("\n".join(report_lines(ident))) + "</pre>"]
    shown = [f for f in ident.fitted if len(f.t_s)]
    if shown:
        fig, axes = subplots(len(shown), 1, figsize=(13, 2.6 * len(shown)), squeeze=False)
        for ax, f in zip(axes[:, 0], shown, strict=True):
            scale = 57.29577951308232 if f.unit == "rad" else 1.0
            unit = "deg" if f.unit == "rad" else f.unit
            style = {"lw": 0.9} if f.name.endswith("attitude") else {"lw": 0, "marker": ".", "ms": 1.5}
            ax.plot(f.t_s, scale * f.measured, color="k", label="measured", **style)
            ax.plot(f.t_s, scale * f.modelled, color="tab:orange", label=f"model (R² {f.r2:.3f})", **style)
            ax.set_ylabel(f"{f.name} [{unit}]"), ax.grid(alpha=0.3), ax.legend(loc="upper right", fontsize=8)
        axes[-1, 0].set_xlabel("t [s]")
        body.append("<h3>Measured vs modelled</h3><img alt='identification fits' "
                    f"src='data:image/png;base64,{_png(fig)}'>")
    return body


def write_report(summary: FlightSummary, series: ReportSeries, out: Path | str, identification: Any = None) -> Path:
    """One HTML file with the summary, the metrics and every figure inlined (opens anywhere, offline); with
    ``identification`` (``mpcflight.identify.model_fit.Identification``), its fits too."""
    out = Path(out)
    figures = _figures(series, summary)
    body = [f"<h1>Flight report: {html.escape(summary.path.name)}</h1>"]
    if not summary.log_complete:
        body.append("<p class='warn'>INCOMPLETE log: " + "<br>".join(html.escape(p) for p in summary.incomplete_parts)
                    + "</p>")
    body.append(f"<pre>{html.escape(format_summary(summary))}</pre>")
    body.append("<h2>Metrics</h2>" + _metrics_table(summary))
    if summary.steps:
        rows = "".join(
            f"<tr><td>{s.t_step_s:.2f}</td><td>{s.size_m:.3f}</td><td>{fmt_value(s.metrics.rise_time_s)}</td>"
            f"<td>{s.metrics.overshoot_pct:.2f}</td><td>{fmt_value(s.metrics.settling_time_s)}</td></tr>"
            for s in summary.steps
        )
        body.append("<h2>Steps</h2><table><tr><th>t [s]</th><th>size [m]</th><th>rise [s]</th><th>overshoot [%]</th>"
                    f"<th>settling [s]</th></tr>{rows}</table>")
    for title, png in figures:
        body.append(f"<h2>{html.escape(title)}</h2><img alt='{html.escape(title)}' src='data:image/png;base64,{png}'>")
    if identification is not None:
        body += _identification_section(identification)
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(summary.path.name)}</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em auto;max-width:1300px;color:#222}}
pre{{background:#f6f6f6;padding:1em;overflow-x:auto;font-size:12px}} img{{max-width:100%}}
table{{border-collapse:collapse;font-size:13px}} th,td{{border:1px solid #ddd;padding:2px 8px;text-align:left}}
table.metrics{{columns:2}} .warn{{color:#a00;font-weight:bold}}</style></head>
<body>{"".join(body)}</body></html>
"""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return out
