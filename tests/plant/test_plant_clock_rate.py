"""The plant clock at a set rate of wall time, with jitter (conditions ``clock:``, ``--clock-*``).

PX4 lockstep SITL runs at 0.85-0.993 of wall time depending on load (issue 13); a companion that assumes the
autopilot's clock keeps up with its own runs ahead of it. The plant can do the same in real time: the schedule
(``plant/pacing.py``) is checked exactly, then a real plant process is timed over a real socket with TIMESYNC,
as a companion times it.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from mpcflight.logread import read_attachments
from plant.cli import build_parser, resolve_config
from plant.config import ClockConfig, PlantConfigError, plant_config_from_mapping
from plant.pacing import ClockPacer
from tests.plant_harness import MavClient, running_plant


# ---- configuration and command line ---------------------------------------------------------------------------
def test_the_default_clock_is_the_wall_and_needs_no_pacer() -> None:
    cfg = plant_config_from_mapping({})
    assert cfg.clock == ClockConfig() and cfg.clock.is_wall
    assert ClockPacer.for_run(cfg.clock, 0, 1.0) is None  # _pace as ever
    assert ClockPacer.for_run(ClockConfig(rate=0.9), 0, math.inf) is None  # free-running ignores it


@pytest.mark.parametrize(
    ("clock", "message"),
    [
        ({"rate": 0.0}, "clock.rate: must be >= 0.05, got 0.0"),
        ({"rate": math.inf}, "clock.rate: must be a finite number, got inf"),
        ({"jitter": -0.01}, "clock.jitter: must be >= 0, got -0.01"),
        ({"jitter": 0.5}, "clock.jitter: must be <= 0.3, got 0.5"),
        ({"period_s": 0.0}, "clock.period_s: must be >= 0.05, got 0.0"),
        ({"step_jitter_ms": -1}, "clock.step_jitter_ms: must be >= 0, got -1"),
        ({"rate": "fast"}, "clock.rate: must be a number, got 'fast'"),
        ({"speed": 2}, "clock.speed: unknown field 'speed'; known fields: rate, jitter, period_s, step_jitter_ms"),
    ],
)
def test_bad_clock_values_are_refused_naming_the_field(clock: dict, message: str) -> None:
    with pytest.raises(PlantConfigError) as err:
        plant_config_from_mapping({"clock": clock}, "c.yaml")
    assert str(err.value).startswith("c.yaml: ") and message in str(err.value), str(err.value)


def test_command_line_flags_override_the_file_field_by_field(tmp_path: Path) -> None:
    conditions = tmp_path / "c.yaml"
    conditions.write_text("clock: {rate: 0.95, period_s: 3.0}\n")
    args = build_parser().parse_args(["--conditions", str(conditions), "--clock-rate", "0.9", "--clock-jitter", "0.05",
                                      "--clock-step-jitter-ms", "1.5", "--position-source", "estimator"])
    cfg = resolve_config(args)
    assert cfg.clock == ClockConfig(rate=0.9, jitter=0.05, period_s=3.0, step_jitter_ms=1.5)
    assert cfg.sensors.local_position.source == "estimator"
    assert resolve_config(build_parser().parse_args(["--conditions", str(conditions)])).clock.rate == 0.95
    with pytest.raises(PlantConfigError, match=r"command line: clock\.jitter: must be <= 0\.3, got 0\.9"):
        resolve_config(build_parser().parse_args(["--clock-jitter", "0.9"]))


# ---- the schedule ---------------------------------------------------------------------------------------------
def test_a_set_rate_stretches_wall_time_exactly() -> None:
    pacer = ClockPacer(ClockConfig(rate=0.9), seed=0)
    for t_us in (0, 10_000, 1_999_999, 2_000_000, 7_350_000):
        assert pacer.wall_s(t_us) == pytest.approx(t_us * 1e-6 / 0.9, abs=1e-9)
    assert ClockPacer(ClockConfig(rate=0.9), 0, speed_factor=2.0).wall_s(3_600_000) == pytest.approx(2.0)
    assert pacer.wall_between_s(1_000_000, 1_900_000) == pytest.approx(1.0)  # no step jitter set


def test_the_rate_varies_per_period_around_the_set_rate_seeded() -> None:
    cfg = ClockConfig(rate=0.9, jitter=0.05, period_s=2.0)
    pacer = ClockPacer(cfg, seed=3)
    rates = np.array([pacer.rate(i) for i in range(2000)])
    assert rates.mean() == pytest.approx(0.9, abs=0.005) and rates.std() == pytest.approx(0.045, rel=0.1)
    assert rates.min() >= 0.9 * (1 - 3 * 0.05) - 1e-12 and rates.max() <= 0.9 * (1 + 3 * 0.05) + 1e-12
    # constant inside a period, the wall time continuous across the boundaries
    assert pacer.rate_at(2_000_000) == pacer.rate_at(3_999_999) == rates[1]
    assert pacer.wall_s(4_000_000) == pytest.approx(2.0 / rates[0] + 2.0 / rates[1])
    assert pacer.wall_s(5_000_000) - pacer.wall_s(4_000_000) == pytest.approx(1.0 / rates[2])
    same, other = ClockPacer(cfg, seed=3), ClockPacer(cfg, seed=4)
    assert [same.rate(i) for i in range(50)] == rates[:50].tolist()
    assert [other.rate(i) for i in range(50)] != rates[:50].tolist()


def test_step_jitter_is_noise_not_drift() -> None:
    pacer = ClockPacer(ClockConfig(step_jitter_ms=2.0), seed=1)
    steps = np.array([pacer.step_jitter_s() for _ in range(20_000)])
    assert steps.std() == pytest.approx(0.002, rel=0.05) and abs(steps.mean()) < 1e-4
    assert np.max(np.abs(steps)) <= 0.006 + 1e-12
    assert pacer.wall_between_s(0, 1_000_000) != pytest.approx(1.0, abs=1e-6)  # a target moved by this step's draw


# ---- a real plant, timed over a real socket -------------------------------------------------------------------
def _timesync(client: MavClient, seconds: float) -> np.ndarray:
    """(wall s at the middle of each round trip, plant s in its answer) of TIMESYNC requests, ~40 a second."""
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        ts1 = time.monotonic_ns()
        with client._lock:
            client.conn.mav.timesync_send(0, ts1)
        answer = client.recv("TIMESYNC", 0.5, lambda m, ts1=ts1: m.tc1 != 0 and m.ts1 == ts1)
        if answer is not None:
            out.append(((ts1 + time.monotonic_ns()) * 0.5e-9, answer.tc1 * 1e-9))
        time.sleep(0.02)
    assert len(out) > 20 * seconds, len(out)
    return np.array(out)


def _per_period(sync: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(period index, measured rate, residuals of the fit) for each full period of plant time in ``sync``."""
    wall, plant = sync[:, 0], sync[:, 1]
    periods, rates, residuals = [], [], []
    for i in range(int(plant[0] // period_s) + 1, int(plant[-1] // period_s)):
        inside = (plant > i * period_s + 0.03) & (plant < (i + 1) * period_s - 0.03)  # away from the edges
        if inside.sum() < 10:
            continue
        slope, icpt = np.polyfit(wall[inside], plant[inside], 1)
        periods.append(i)
        rates.append(slope)
        residuals.extend(plant[inside] - (slope * wall[inside] + icpt))
    return np.array(periods), np.array(rates), np.array(residuals)


@pytest.mark.serial
def test_a_real_plant_at_rate_09_answers_timesync_on_a_clock_at_09_of_the_wall(tmp_path: Path) -> None:
    with running_plant(tmp_path, "--clock-rate", "0.9") as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            sync = _timesync(client, 4.0)
            stamps = []
            for _ in range(40):  # and the message stamps: ATTITUDE's time_boot_ms against its arrival
                att = client.recv("ATTITUDE", 1.0)
                assert att is not None
                stamps.append((time.monotonic(), att.time_boot_ms * 1e-3))
        finally:
            client.close()
    rate, _ = np.polyfit(sync[:, 0], sync[:, 1], 1)
    assert rate == pytest.approx(0.9, abs=0.01)
    stamp_rate, _ = np.polyfit(*np.array(stamps).T, 1)
    assert stamp_rate == pytest.approx(0.9, abs=0.03)
    _, rates, residuals = _per_period(sync, 0.5)  # no jitter: every half second at 0.9, little spread
    assert np.all(np.abs(rates - 0.9) < 0.03), rates
    assert residuals.std() < 0.006
    recorded = json.loads(read_attachments(plant.log_path, {"plant_config.json"})["plant_config.json"])
    assert recorded["clock"] == {"rate": 0.9, "jitter": 0.0, "period_s": 2.0, "step_jitter_ms": 0.0}


@pytest.mark.serial
def test_a_real_plant_with_clock_jitter_follows_its_seeded_rates_and_jitters(tmp_path: Path) -> None:
    cfg = ClockConfig(rate=0.9, jitter=0.1, period_s=0.5, step_jitter_ms=15.0)
    with running_plant(tmp_path, "--seed", "5", "--clock-rate", "0.9", "--clock-jitter", "0.1", "--clock-period",
                       "0.5", "--clock-step-jitter-ms", "15", log=False) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            sync = _timesync(client, 5.0)
        finally:
            client.close()
    periods, rates, residuals = _per_period(sync, cfg.period_s)
    pacer = ClockPacer(cfg, seed=5)
    expected = np.array([pacer.rate(i) for i in periods])
    assert len(periods) >= 6 and expected.std() > 0.04  # the seed's rates do vary
    assert np.corrcoef(rates, expected)[0, 1] > 0.8, (rates, expected)
    assert np.mean(np.abs(rates - expected) < 0.06) >= 0.8, (rates, expected)
    overall, _ = np.polyfit(sync[:, 0], sync[:, 1], 1)
    assert 0.8 < overall < 1.0
    assert residuals.std() > 0.007  # the per-step jitter, beyond the 10 ms blocks' own spread (~3.5 ms)
