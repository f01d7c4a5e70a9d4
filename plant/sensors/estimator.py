"""LOCAL_POSITION_NED as a fused estimator's output (PX4's EKF2), not as a motion-capture position.

PX4's local position and velocity come out of its own estimator: each is smooth, but the position is not the
integral of the velocity. Measured on PX4 SITL (SIH, issue 13): d(pos)/dt - vel is 5-14 cm/s rms (peaks
0.7 m/s), the position wanders by a few cm to tens of cm, and at rest the local z sits up to +-0.39 m off the
ground truth, a different offset every run. A companion tuned on motion capture (mm-consistent position and
velocity) calls that divergence; this source is there so that CI sees it.

The errors, per NED axis, advanced at every sensor update with an exact discretisation (any block length):

* position drift rate ``u``: Gauss-Markov, std ``pos_drift_std_mps``, correlation time ``pos_drift_tau_s``;
* position wander ``e_p``: ``d e_p/dt = u - e_p / pos_wander_tau_s`` (the estimator pulls its position back
  towards its aiding source), so ``std(e_p) = tau_w * std(u) * sqrt(tau_u / (tau_u + tau_w))``;
* velocity: the truth through a first-order lag ``vel_lag_s``, plus a Gauss-Markov error ``e_v`` (std
  ``vel_error_std_mps``, correlation time ``vel_error_tau_s``);
* z: a constant origin offset, drawn per seed uniformly in +-``z_offset_max_m`` (or ``z_offset_m``).

So ``d(pos)/dt - vel = u - e_p / tau_w - e_v + (v - lag(v))``, of rms
``sqrt(std(u)^2 tau_w / (tau_u + tau_w) + std(e_v)^2)`` in hover (the defaults: 7.5 cm/s on x and y, 5.6 on z,
12 in 3-D; ``bench/bench_local_position.py`` measures it), more while the vehicle accelerates (the lag). Every
number comes from one Generator seeded by (seed, 100), drawn in blocks, 6 normals per update: a seed gives the
same output for the same sequence of update times.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from plant.sensors.sensors import LocalPositionSpec

ESTIMATOR_SEED_INDEX = 100  # beside the sensors' (seed, index) streams, far from their indices
_DRAW_BLOCK = 512  # updates per Generator call


class FusedPositionOutput:
    """The estimator's position and velocity (NED) at the newest update: truth plus the error processes."""

    def __init__(self, spec: LocalPositionSpec, seed: int, noise_scale: float = 1.0) -> None:
        self.spec = spec
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), ESTIMATOR_SEED_INDEX]))
        self._rng = rng
        offset = spec.z_offset_m
        draw = float(rng.random())  # drawn whether or not it is used: the error streams stay the same
        self.z_offset_m = offset if offset is not None else spec.z_offset_max_m * (2.0 * draw - 1.0)
        self._std_u = [noise_scale * s for s in spec.pos_drift_std_mps]
        self._std_v = [noise_scale * s for s in spec.vel_error_std_mps]
        tau_u, tau_w = spec.pos_drift_tau_s, spec.pos_wander_tau_s
        # Start in the processes' stationary spread (marginals), so that statistics hold from the first second.
        start = rng.standard_normal(9).tolist()
        self._u = [start[i] * self._std_u[i] for i in range(3)]
        wander = tau_w * math.sqrt(tau_u / (tau_u + tau_w))
        self._e_p = [start[3 + i] * self._std_u[i] * wander for i in range(3)]
        self._e_v = [start[6 + i] * self._std_v[i] for i in range(3)]
        self._vel_lag: list[float] | None = None
        self._t_s: float | None = None
        self._dt_s = -1.0  # the block length the coefficients below are for
        self._coef = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._lag = 0.0
        self._normals: list[float] = []
        self._i = 0
        self.t_s = -math.inf  # the newest update's time
        self.pos_ned_m = [0.0, 0.0, 0.0]
        self.vel_ned_mps = [0.0, 0.0, 0.0]

    def _coefficients(self, dt: float) -> tuple[float, float, float, float, float, float]:
        """(a_u, sqrt(1 - a_u^2), b_w, tau_w (1 - b_w), a_v, sqrt(1 - a_v^2)) plus the lag's, for a block ``dt``."""
        if dt != self._dt_s:
            s = self.spec
            a_u, b_w, a_v = (math.exp(-dt / s.pos_drift_tau_s), math.exp(-dt / s.pos_wander_tau_s),
                             math.exp(-dt / s.vel_error_tau_s))
            self._lag = math.exp(-dt / s.vel_lag_s) if s.vel_lag_s > 0.0 else 0.0
            self._coef = (a_u, math.sqrt(1.0 - a_u * a_u), b_w, s.pos_wander_tau_s * (1.0 - b_w), a_v,
                          math.sqrt(1.0 - a_v * a_v))
            self._dt_s = dt
        return self._coef

    def update(self, t_s: float, pos_ned_m: list[float], vel_ned_mps: list[float]) -> None:
        """Advance the errors to ``t_s`` and form the output from the truth at ``t_s``."""
        if self._t_s is None or self._vel_lag is None:
            self._vel_lag = list(vel_ned_mps)
        else:
            dt = t_s - self._t_s
            if dt > 0.0:
                a_u, k_u, b_w, g_w, a_v, k_v = self._coefficients(dt)
                lag = self._lag
                i = self._i
                if i + 6 > len(self._normals):
                    self._normals, i = self._rng.standard_normal(6 * _DRAW_BLOCK).tolist(), 0
                n = self._normals
                u, e_p, e_v, v_f, su, sv = self._u, self._e_p, self._e_v, self._vel_lag, self._std_u, self._std_v
                for ax in range(3):
                    u[ax] = a_u * u[ax] + k_u * su[ax] * n[i + ax]
                    e_p[ax] = b_w * e_p[ax] + g_w * u[ax]
                    e_v[ax] = a_v * e_v[ax] + k_v * sv[ax] * n[i + 3 + ax]
                    v_f[ax] = lag * v_f[ax] + (1.0 - lag) * vel_ned_mps[ax]
                self._i = i + 6
        self._t_s = self.t_s = t_s
        e_p, e_v, v_f = self._e_p, self._e_v, self._vel_lag
        self.pos_ned_m = [pos_ned_m[0] + e_p[0], pos_ned_m[1] + e_p[1], pos_ned_m[2] + e_p[2] + self.z_offset_m]
        self.vel_ned_mps = [v_f[0] + e_v[0], v_f[1] + e_v[1], v_f[2] + e_v[2]]



def inconsistency_mps(t_s: np.ndarray, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray,
                      window_s: float | None = None) -> np.ndarray:
    """d(pos)/dt - vel (N x 3 samples -> rows of m/s): how far the position departs from the integral of its
    own velocity, the figure issue 13 measured on PX4 (5-14 cm/s rms, peaks 0.7 m/s).

    Between consecutive samples by default (the message rate: white sensor noise counts too, mocap + flow at
    50 Hz give ~11 cm/s of it); over ``window_s`` the position's change against the velocity's trapezoidal
    integral, which averages white noise out and leaves what is correlated (mocap + flow ~1.6 cm/s over 0.2 s,
    the estimator about what it had)."""
    t, p, v = np.asarray(t_s, float), np.asarray(pos_ned_m, float), np.asarray(vel_ned_mps, float)
    dt = np.diff(t)[:, None]
    if window_s is None:
        return np.diff(p, axis=0) / dt - 0.5 * (v[1:] + v[:-1])
    k = max(1, round(window_s / float(np.median(dt))))
    integral = np.vstack([np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) * dt, axis=0)])
    span = (t[k:] - t[:-k])[:, None]
    return (p[k:] - p[:-k] - (integral[k:] - integral[:-k])) / span
