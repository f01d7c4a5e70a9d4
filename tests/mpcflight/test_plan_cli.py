"""`mpcflight plan`: the real command on the paper's five Lissajous missions reproduces Table III's pattern."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LISSAJOUS = [str(ROOT / "missions" / f"lissajous_{i}.yaml") for i in range(1, 6)]


def _plan(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mpcflight", "plan", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=240)


@pytest.fixture(scope="module")
def table() -> dict:
    """The JSON plan of Lissajous (1)-(5), feasibility only (--solves 0: no timing enters the decision)."""
    proc = _plan(*LISSAJOUS, "--json", "--compare-paper", "--solves", "0")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _column(table: dict, controller: str, metric: str) -> list[float]:
    return [m["metrics"][controller][metric] for m in table["missions"]]


def test_metrics_fall_as_the_lissajous_gets_more_aggressive(table: dict) -> None:
    assert [m["mission"] for m in table["missions"]] == [f"lissajous_{i}" for i in range(1, 6)]
    a_max = [m["reference"]["max_acc_mps2"] for m in table["missions"]]
    assert a_max == sorted(a_max)
    for controller in ("lmpc", "nmpc"):
        for metric in ("pfm", "af"):
            values = _column(table, controller, metric)
            assert all(a > b for a, b in itertools.pairwise(values)), (controller, metric, values)


def test_pfm_lmpc_turns_negative_at_lissajous_4(table: dict) -> None:
    pfm = _column(table, "lmpc", "pfm")
    assert [p < 0.0 for p in pfm] == [False, False, False, True, True]


def test_nmpc_stays_well_above_lmpc(table: dict) -> None:
    for metric in ("pfm", "af"):
        lmpc, nmpc = _column(table, "lmpc", metric), _column(table, "nmpc", metric)
        assert all(n > lm + 0.05 for n, lm in zip(nmpc, lmpc, strict=True)), (metric, lmpc, nmpc)


def test_recipe_picks_lmpc_then_nmpc(table: dict) -> None:
    choices = [m["feasibility_choice"] for m in table["missions"]]
    assert choices == ["lmpc", "lmpc", "lmpc", "nmpc", "nmpc"]
    af = _column(table, "lmpc", "af")
    assert [a > 0.5 for a in af] == [True, True, True, False, False]  # the rule the paper states
    for m in table["missions"]:
        if m["timings"]["nmpc"]["available"]:
            assert m["controller"] == m["feasibility_choice"]
        else:  # no NMPC to fly: the budget allows nothing else
            assert m["controller"] == "lmpc"
            assert (m["rule"] == "budget_only_lmpc") == (m["feasibility_choice"] == "nmpc")
    assert all(c["ok"] for c in table["table_iii_pattern"]), table["table_iii_pattern"]
    assert all("paper" in m for m in table["missions"])


def test_limits_are_stated(table: dict) -> None:
    sets = table["missions"][0]["sets"]
    assert sets["lmpc"]["tilt_source"] == "small-angle bound"
    assert 0.11 < sets["lmpc"]["tilt_rad"] < 0.17
    assert sets["lmpc"]["thrust_n"][0] < sets["lmpc"]["thrust_n"][1]
    assert sets["nmpc"]["max_tilt_rad"] > sets["lmpc"]["tilt_rad"]


def test_text_table_budget_and_figure(tmp_path: Path) -> None:
    figure = tmp_path / "fig5.png"
    proc = _plan(LISSAJOUS[2], LISSAJOUS[3], "--solves", "15", "--figure", str(figure), "--compare-paper")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "LMPC set: |a_xy| <= g *" in out and "NMPC set:" in out
    assert "lissajous_3" in out and "lissajous_4" in out
    assert "ours vs paper" in out
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    proc = _plan(LISSAJOUS[3], "--solves", "15", "--json")
    plan = json.loads(proc.stdout)["missions"][0]
    lm = plan["timings"]["lmpc"]
    assert lm["solves"] == 15 and 0.0 < lm["median_s"] <= lm["p99_s"]
    assert lm["fits"] == (lm["p99_s"] <= lm["budget_fraction"] * lm["dt_s"])
    assert lm["share_p99"] == pytest.approx(lm["p99_s"] / lm["dt_s"])


def test_bad_missions_are_reported_by_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\ntrajectory: {type: lisajous}\n")
    proc = _plan(str(bad), str(tmp_path / "missing.yaml"), "--solves", "0")
    assert proc.returncode == 2
    assert f"{bad}:2:" in proc.stderr and "missing.yaml" in proc.stderr
    proc = _plan(LISSAJOUS[0], "--lmpc-small-angle-rad", "-1")
    assert proc.returncode == 2 and "--lmpc-small-angle-rad" in proc.stderr
