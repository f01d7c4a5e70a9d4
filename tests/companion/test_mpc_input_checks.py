"""The controllers' per-tick input checks (``mpc_common``) and the float fast paths they tick through."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.control.commands import clip_tilt
from companion.control.mpc_common import check_reference, check_vector
from companion.control.types import ReferenceWindow
from flightcore.frames import wrap_pi

N, DT = 30, 0.05
GRID = DT * np.arange(N + 1)


def _window(t_s: np.ndarray) -> ReferenceWindow:
    zeros = np.zeros((t_s.size, 3))
    return ReferenceWindow(t_s=t_s, pos_enu_m=zeros, vel_enu_mps=zeros.copy(), acc_enu_mps2=zeros.copy())


def test_check_vector_names_the_field_for_shape_nan_and_inf():
    out = check_vector("x0", [1.0] * 9, 9)
    assert out.dtype == float and out.shape == (9,)
    with pytest.raises(ValueError, match=r"x0: expected shape \(9,\)"):
        check_vector("x0", np.zeros(8), 9)
    for bad in (math.nan, math.inf, -math.inf):
        x = np.zeros(9)
        x[4] = bad
        with pytest.raises(ValueError, match="x0: contains non-finite"):
            check_vector("x0", x, 9)


def test_check_reference_accepts_the_grid_from_any_start_with_jitter():
    for t0 in (0.0, 3.0, 1234.5678):
        check_reference(_window(t0 + GRID), N, DT, GRID)
        jitter = t0 + GRID + np.random.default_rng(1).uniform(-5e-7, 5e-7, N + 1)
        check_reference(_window(jitter), N, DT, GRID)
    check_reference(_window(DT * np.arange(N + 5)), N, DT, GRID)  # longer windows are fine


def test_check_reference_rejects_wrong_type_length_spacing_and_one_misplaced_sample():
    with pytest.raises(TypeError, match="ReferenceWindow"):
        check_reference(object(), N, DT, GRID)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="the horizon needs 31"):
        check_reference(_window(DT * np.arange(N)), N, DT, GRID)
    with pytest.raises(ValueError, match="not sampled at the controller's dt"):
        check_reference(_window(1.01 * DT * np.arange(N + 1)), N, DT, GRID)
    for k, shift in ((15, 1e-4), (15, -1e-4), (N, 2e-4), (0, -1e-4)):
        t = 2.0 + GRID.copy()
        t[k] += shift
        with pytest.raises(ValueError, match="not sampled at the controller's dt"):
            check_reference(_window(t), N, DT, GRID)


def test_wrap_pi_on_a_float_equals_the_array_path():
    rng = np.random.default_rng(7)
    values = np.concatenate([rng.uniform(-50.0, 50.0, 2000), [math.pi, -math.pi, 0.0, 3 * math.pi, -1e-300]])
    as_array = wrap_pi(values)
    for v, want in zip(values.tolist(), as_array.tolist(), strict=True):
        got = wrap_pi(v)
        assert type(got) is float and got == want
    assert math.isnan(wrap_pi(math.nan))


def test_clip_tilt_scales_into_the_disc_and_never_hides_a_nan():
    assert clip_tilt(0.1, -0.2, 0.5) == (0.1, -0.2)
    roll, pitch = clip_tilt(0.6, 0.8, 0.5)
    assert math.hypot(roll, pitch) == pytest.approx(0.5, abs=1e-15) and roll / pitch == pytest.approx(0.75)
    roll, pitch = clip_tilt(math.nan, 0.1, 0.5)  # left for the controller's finite-command check to catch
    assert math.isnan(roll) and pitch == 0.1
    assert all(math.isnan(v) for v in clip_tilt(math.nan, math.nan, 0.5))
