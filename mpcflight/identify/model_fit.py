"""From fits to the vehicle model file: what was identified, what was kept from the base model and why.

The model file is the one missions already load (``companion.model.vehicle_model``); its header comments name
the logs, each fit's quality (residual RMS, R², 95 % intervals) and the excitations used, so the file says
where its numbers came from.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml

from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from mpcflight.identify import fit as fits
from mpcflight.identify.series import FlightSeries

NOISE_FLOOR = {"position_m": 2e-4, "velocity_mps": 5e-3, "attitude_rad": 8.7e-4}  # written at least this


@dataclass(frozen=True)
class Identification:
    model: VehicleModel
    base_name: str
    mass_source: str
    results: tuple[fits.Fit | fits.Refused, ...]
    dead_time: bool
    noise: dict[str, fits.Estimate]
    logs: tuple[str, ...]
    flight_s: float

    @property
    def refused(self) -> list[fits.Refused]:
        return [r for r in self.results if isinstance(r, fits.Refused)]

    @property
    def fitted(self) -> list[fits.Fit]:
        return [r for r in self.results if isinstance(r, fits.Fit)]

    def fit_named(self, name: str) -> fits.Fit | None:
        return next((f for f in self.fitted if f.name == name), None)


def identify(series: Sequence[FlightSeries], base: VehicleModel, mass_kg: float | None = None,
             dead_time: bool = False, name: str | None = None,
             drag_speed_mps: float = fits.DRAG_SPEED_MPS) -> Identification:
    """Fit every parameter the logs carry; the rest stays the base model's (listed as refused).

    The attitude is always fitted with its dead time d. The model written holds it as a first-order lag of
    time constant tau + d and no dead time (the default: the form the companion flies best, measured on the
    plant, polygon_agile 2.4 against 3.0 cm, and on PX4 SIH, 7.8 against 12.3 cm), or with ``dead_time`` as
    tau, ``attitude_delay_s`` and ``thrust_delay_s`` (the companion then predicts through them)."""
    logged_mass = next((s.mass_kg for s in series if s.mass_kg is not None), None)
    if mass_kg is not None:
        mass, mass_source = float(mass_kg), "given (--mass-kg)"
    elif logged_mass is not None:
        mass, mass_source = float(logged_mass), "the model the log was flown with"
    else:
        mass, mass_source = base.mass_kg, f"the base model {base.name} (weigh the vehicle: --mass-kg)"
    results: list[fits.Fit | fits.Refused] = []
    data: dict[str, Any] = base.model_dump()
    data["mass_kg"] = mass
    if name:
        data["name"] = name
    delays = []
    for axis in fits.AXES:
        res = fits.fit_attitude_axis(series, axis)
        results.append(res)
        if isinstance(res, fits.Fit):
            tau, delay = res.params["tau_s"].value, res.params["delay_s"].value
            data[axis] = {"tau_s": tau if dead_time else tau + delay, "gain": res.params["gain"].value}
            if axis != "yaw":
                delays.append(delay)
    data["attitude_delay_s"] = 0.0
    data["thrust_delay_s"] = None
    if dead_time and len(delays) == 2:
        data["attitude_delay_s"] = float(np.mean(delays))  # one dead time for roll and pitch (the model's)
    thrust_delay = fits.fit_thrust_delay(series)
    thrust_delay_s = fits.THRUST_DELAY_S if thrust_delay is None else thrust_delay.value
    vertical = fits.fit_vertical(series, thrust_delay_s, speed_mps=drag_speed_mps)
    if isinstance(vertical, fits.Fit) and thrust_delay is not None:
        vertical = dataclasses.replace(vertical, params={**vertical.params, "thrust_delay_s": thrust_delay})
        if dead_time:
            data["thrust_delay_s"] = thrust_delay.value
    results.append(vertical)
    hover = base.hover_thrust
    drag = list(base.drag_lin_n_per_mps)
    if isinstance(vertical, fits.Fit):
        hover = vertical.params["hover_thrust"].value
        data["hover_thrust"] = hover
        if "drag_z_per_kg" in vertical.params:
            drag[2] = max(vertical.params["drag_z_per_kg"].value, 0.0) * mass
        else:
            results.append(fits.Refused("drag_z", "no vertical motion: kept the base model's"))
    for axis in (0, 1):
        res = fits.fit_horizontal_drag(series, hover, axis, thrust_delay_s, speed_mps=drag_speed_mps)
        results.append(res)
        if isinstance(res, fits.Fit):
            drag[axis] = max(res.params[f"drag_{'xyz'[axis]}_per_kg"].value, 0.0) * mass
    data["drag_lin_n_per_mps"] = drag
    noise = fits.measurement_noise(series)
    if noise:
        # a simulated, noise-free source measures ~0 (ArduCopter SITL: 0.08 mm): an EKF told so is brittle
        data["measurement_noise"] = {k: max(float(v.value), NOISE_FLOOR[k]) for k, v in noise.items()}
    # the thrust limits keep their share of full thrust, which the identified map puts at m g / hover
    full_n = mass * GRAVITY_MPS2 / hover
    data["limits"] = {**data["limits"],
                      "min_thrust_n": base.limits.min_thrust_n / base.max_thrust_full_n * full_n,
                      "max_thrust_n": base.limits.max_thrust_n / base.max_thrust_full_n * full_n}
    model = VehicleModel.model_validate(_rounded(data))
    return Identification(model, base.name, mass_source, tuple(results), dead_time, noise,
                          tuple(s.source for s in series), sum(s.flight_s for s in series))


def _rounded(value: Any) -> Any:
    """Six significant digits: a model file a person can read, far finer than any interval."""
    if isinstance(value, float):
        return float(f"{value:.6g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_rounded(v) for v in value]
    return value


def _fmt(est: fits.Estimate) -> str:
    lo, hi = est.ci95
    unit = f" {est.unit}" if est.unit else ""
    return f"{est.value:.4g}{unit} [{lo:.4g}, {hi:.4g}]"


def report_lines(ident: Identification) -> list[str]:
    """The fit, one line per parameter group: what the header and the printed table say."""
    form = ("tau, attitude_delay_s, thrust_delay_s as fitted (--dead-time)" if ident.dead_time else
            "attitude as a first-order lag of tau + delay_s, no dead time (--dead-time: as fitted)")
    lines = [f"logs: {', '.join(ident.logs)} ({ident.flight_s:.1f} s of flight)",
             f"mass {ident.model.mass_kg:g} kg from {ident.mass_source}; base model {ident.base_name}",
             f"model written: {form}"]
    for r in ident.results:
        if isinstance(r, fits.Refused):
            lines.append(f"{r.parameter}: REFUSED, {r.reason}")
            continue
        params = "; ".join([f"{k} {_fmt(v)}" for k, v in r.params.items()] + list(r.notes))
        segs = f"; segments {', '.join(r.segments)}" if r.segments else ""
        lines.append(f"{r.name}: {params}; residual RMS {r.residual_rms:.3g} {r.unit}, R² {r.r2:.3f}, "
                     f"n {r.n_samples}{segs}")
    if ident.noise:
        lines.append("measurement noise (1 sigma): " + "; ".join(f"{k} {_fmt(v)}" for k, v in ident.noise.items()))
        floored = [k for k, v in ident.noise.items() if v.value < NOISE_FLOOR[k]]
        if floored:
            lines.append(f"measurement noise written at its floor for {', '.join(floored)} "
                         f"({', '.join(f'{NOISE_FLOOR[k]:g}' for k in floored)}): a source this quiet is simulated")
    return lines


def model_yaml(ident: Identification) -> str:
    header = ["Identified by `mpcflight identify` (mpcflight/identify, docs/identify.md); 95 % intervals in []."]
    header += report_lines(ident)
    body = yaml.safe_dump(ident.model.model_dump(exclude_none=True), sort_keys=False)
    return "".join(f"# {line}\n" for line in header) + body


def to_json(ident: Identification) -> dict[str, Any]:
    """Machine-readable fit report (``identify --json``)."""
    out: dict[str, Any] = {"logs": list(ident.logs), "flight_s": ident.flight_s, "mass_source": ident.mass_source,
                           "base_model": ident.base_name, "model": ident.model.model_dump(), "fits": {},
                           "refused": {r.parameter: r.reason for r in ident.refused},
                           "measurement_noise": {k: {"value": v.value, "ci95": list(v.ci95)}
                                                 for k, v in ident.noise.items()}}
    for f in ident.fitted:
        out["fits"][f.name] = {
            "params": {k: {"value": v.value, "ci95": list(v.ci95), "unit": v.unit}
                       for k, v in f.params.items()},
            "notes": list(f.notes),
            "residual_rms": f.residual_rms, "r2": f.r2, "n_samples": f.n_samples, "segments": list(f.segments),
        }
    return out
