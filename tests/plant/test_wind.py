"""Wind: mean, Dryden turbulence statistics and determinism, prescribed series, bad series files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from plant.dynamics.wind import DrydenConfig, WindConfig, WindError, WindModel, load_series_csv

RATE_HZ = 100.0


def gust_series(cfg: WindConfig, seed: int, seconds: float) -> np.ndarray:
    model = WindModel(cfg, seed=seed, sample_rate_hz=RATE_HZ)
    return np.array([model.velocity_ned_mps(k / RATE_HZ) for k in range(int(seconds * RATE_HZ))])


def autocorr(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.mean(x[:-lag] * x[lag:]))


@pytest.fixture(scope="module")
def long_gusts() -> tuple[DrydenConfig, np.ndarray]:
    """2000 s of gusts with correlation time L/V = 1 s: ~1000 independent stretches per axis."""
    dryden = DrydenConfig(sigma_uvw_mps=(1.5, 1.0, 0.5), length_uvw_m=(10.0, 10.0, 5.0), airspeed_mps=10.0)
    return dryden, gust_series(WindConfig(gusts=dryden), seed=11, seconds=2000.0)


def test_mean_wind_is_constant() -> None:
    model = WindModel(WindConfig(mean_ned_mps=(3.0, -2.0, 0.5)), seed=0)
    for t in (0.0, 1.0, 123.4):
        assert model.velocity_ned_mps(t) == pytest.approx([3.0, -2.0, 0.5])


def test_dryden_std_matches_sigma(long_gusts) -> None:
    dryden, series = long_gusts
    std = series.std(axis=0)  # no mean wind: u = north, v = east, w = down
    assert std == pytest.approx(dryden.sigma_uvw_mps, rel=0.1)
    assert np.abs(series.mean(axis=0)) == pytest.approx(np.zeros(3), abs=0.15)


def test_dryden_autocorrelation_has_the_handbook_shape(long_gusts) -> None:
    """u: R(tau) = s^2 exp(-V tau / L); v, w: R = s^2 exp(-x)(1 - x/2), x = V tau / L (zero at x = 2)."""
    dryden, series = long_gusts
    v_air = dryden.airspeed_mps
    l_u, l_v, l_w = dryden.length_uvw_m
    var = series.var(axis=0)
    lag_u = round(l_u / v_air * RATE_HZ)
    assert autocorr(series[:, 0], lag_u) / var[0] == pytest.approx(np.exp(-1.0), abs=0.08)
    for axis, length in ((1, l_v), (2, l_w)):
        lag_one = round(length / v_air * RATE_HZ)
        assert autocorr(series[:, axis], lag_one) / var[axis] == pytest.approx(0.5 * np.exp(-1.0), abs=0.08)
        assert abs(autocorr(series[:, axis], 2 * lag_one) / var[axis]) < 0.08


def test_gust_axes_follow_the_mean_wind() -> None:
    dryden = DrydenConfig(sigma_uvw_mps=(2.0, 0.5, 0.3), length_uvw_m=(5.0, 5.0, 5.0), airspeed_mps=10.0)
    cfg = WindConfig(mean_ned_mps=(3.0, 4.0, 0.0), gusts=dryden)
    series = gust_series(cfg, seed=5, seconds=600.0)
    along = np.array([0.6, 0.8, 0.0])
    across = np.array([-0.8, 0.6, 0.0])
    gust = series - np.array(cfg.mean_ned_mps)
    assert np.std(gust @ along) == pytest.approx(2.0, rel=0.12)
    assert np.std(gust @ across) == pytest.approx(0.5, rel=0.12)
    assert series.mean(axis=0)[:2] == pytest.approx([3.0, 4.0], abs=0.3)


def test_gusts_are_deterministic_for_a_seed() -> None:
    cfg = WindConfig(gusts=DrydenConfig(sigma_uvw_mps=(1.0, 1.0, 1.0), length_uvw_m=(20.0, 20.0, 10.0)))
    a = gust_series(cfg, seed=7, seconds=30.0)
    b = gust_series(cfg, seed=7, seconds=30.0)
    c = gust_series(cfg, seed=8, seconds=30.0)
    assert np.array_equal(a, b)
    assert np.max(np.abs(a - c)) > 0.5
    # The query pattern does not change the sequence: sparse queries see the same samples.
    sparse = WindModel(cfg, seed=7)
    for k in range(0, 3000, 37):
        assert np.array_equal(sparse.velocity_ned_mps(k / RATE_HZ + 0.004), a[k])


def test_gusts_are_held_between_samples_and_need_forward_time() -> None:
    cfg = WindConfig(gusts=DrydenConfig(sigma_uvw_mps=(1.0, 1.0, 1.0), length_uvw_m=(20.0, 20.0, 10.0)))
    model = WindModel(cfg, seed=1, sample_rate_hz=50.0)
    assert np.array_equal(model.velocity_ned_mps(0.100), model.velocity_ned_mps(0.119))
    assert not np.array_equal(model.velocity_ned_mps(0.119), model.velocity_ned_mps(0.120))
    model.velocity_ned_mps(100.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        model.velocity_ned_mps(1.0)
    with pytest.raises(ValueError, match="t_s"):
        model.velocity_ned_mps(float("nan"))


def test_low_altitude_scales_follow_the_handbook() -> None:
    """MIL-HDBK-1797 at h = 50 ft, W20 = 30 kt.

    sigma_w = 0.1 W20, L_w = h / 2, L_u = h / (0.177 + 0.000823 h)^1.2, sigma_u = sigma_w / (...)^0.4.
    """
    kt = 0.514444
    cfg = DrydenConfig.low_altitude(altitude_m=50 * 0.3048, wind_at_6m_mps=30 * kt)
    assert cfg.sigma_uvw_mps[2] == pytest.approx(3.0 * kt)
    assert cfg.length_uvw_m[2] == pytest.approx(25 * 0.3048)
    assert cfg.length_uvw_m[0] == pytest.approx(50 / (0.177 + 0.000823 * 50) ** 1.2 * 0.3048)
    assert cfg.sigma_uvw_mps[0] == pytest.approx(3.0 * kt / (0.177 + 0.000823 * 50) ** 0.4)


def test_series_is_interpolated_and_held() -> None:
    cfg = WindConfig(
        mean_ned_mps=(1.0, 0.0, 0.0),
        series=[
            {"t_s": 2.0, "wind_ned_mps": (0.0, 0.0, 0.0)},
            {"t_s": 4.0, "wind_ned_mps": (2.0, -4.0, 1.0)},
            {"t_s": 5.0, "wind_ned_mps": (0.0, 0.0, 0.0)},
        ],
    )
    model = WindModel(cfg, seed=0)
    assert model.velocity_ned_mps(0.0) == pytest.approx([1.0, 0.0, 0.0])  # held before the span
    assert model.velocity_ned_mps(3.0) == pytest.approx([2.0, -2.0, 0.5])
    assert model.velocity_ned_mps(4.0) == pytest.approx([3.0, -4.0, 1.0])
    assert model.velocity_ned_mps(4.75) == pytest.approx([1.5, -1.0, 0.25])
    assert model.velocity_ned_mps(60.0) == pytest.approx([1.0, 0.0, 0.0])  # held after


def test_series_file_loads_relative_to_base_dir(tmp_path: Path) -> None:
    (tmp_path / "gust.csv").write_text("t_s,vn,ve,vd\n0,0,0,0\n10,5,-5,1\n")
    cfg = WindConfig.model_validate({"series_file": "gust.csv"}, context={"base_dir": tmp_path})
    model = WindModel(cfg, seed=0)
    assert model.velocity_ned_mps(2.0) == pytest.approx([1.0, -1.0, 0.2])
    t, v = load_series_csv(tmp_path / "gust.csv")
    assert t.tolist() == [0.0, 10.0] and v.shape == (2, 3)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("time,vn,ve,vd\n0,0,0,0\n", "row 1: header"),
        ("t_s,vn,ve,vd\n0,0,0,0\n1,2,x,0\n", "row 3: ve: not a number"),
        ("t_s,vn,ve,vd\n0,0,0,0\n1,2,3\n", "row 3: expected 4 columns"),
        ("t_s,vn,ve,vd\n0,0,0,0\n2,0,0,0\n1,0,0,0\n", "row 4: t_s: times must increase"),
        ("t_s,vn,ve,vd\n0,nan,0,0\n", "row 2: vn: must be finite"),
        ("t_s,vn,ve,vd\n", "no data rows"),
        ("", "empty"),
    ],
)
def test_bad_series_file_names_file_and_row(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(WindError, match=match) as info:
        load_series_csv(path)
    assert str(path) in str(info.value)
    with pytest.raises(ValidationError, match=match):
        WindConfig(series_file=path)


def test_bad_wind_config_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(WindError, match="not found"):
        load_series_csv(tmp_path / "missing.csv")
    with pytest.raises(ValidationError, match=r"series\.1\.t_s"):
        WindConfig(series=[{"t_s": 1.0, "wind_ned_mps": (0, 0, 0)}, {"t_s": 1.0, "wind_ned_mps": (0, 0, 0)}])
    with pytest.raises(ValidationError, match="sigma_uvw_mps"):
        DrydenConfig(sigma_uvw_mps=(-1.0, 1.0, 1.0), length_uvw_m=(1.0, 1.0, 1.0))
    with pytest.raises(ValidationError, match="length_uvw_m"):
        DrydenConfig(sigma_uvw_mps=(1.0, 1.0, 1.0), length_uvw_m=(0.0, 1.0, 1.0))
    with pytest.raises(ValidationError, match="extra"):
        WindConfig.model_validate({"mean_ned_mps": (0, 0, 0), "gust": {}})
    with pytest.raises(ValidationError, match="mean_ned_mps"):
        WindConfig(mean_ned_mps=(float("nan"), 0.0, 0.0))


@pytest.mark.parametrize(
    "length_m, airspeed_mps", [((50.0, 50.0, 10.0), 7.651434070853533e36), ((1e-9, 1.0, 1.0), 5.0)]
)
def test_gusts_faster_than_any_real_air_are_refused_by_name(length_m, airspeed_mps) -> None:
    """Found by the conditions fuzz: an absurd airspeed made the Dryden filter infinite, a bare numpy error."""
    with pytest.raises(ValidationError, match=r"length_uvw_m / airspeed_mps: correlation time .* is under"):
        DrydenConfig(sigma_uvw_mps=(0.5, 0.5, 0.2), length_uvw_m=length_m, airspeed_mps=airspeed_mps)
    ok = DrydenConfig(sigma_uvw_mps=(0.5, 0.5, 0.2), length_uvw_m=(0.05, 0.05, 0.05), airspeed_mps=50.0)
    model = WindModel(WindConfig(gusts=ok), seed=1)
    assert np.all(np.isfinite(model.velocity_ned_mps(3.0)))
