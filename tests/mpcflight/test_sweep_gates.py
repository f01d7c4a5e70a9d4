"""Seed 003's Tables I-III as sweeps: the ``variant`` axis (several overrides under one name), the shipped sweep
files, and the paper's rows printed beside ours."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.mission.schema import parse_mission
from mpcflight.sweep.paper import TABLE_I_003, TABLE_III_003
from mpcflight.sweep.spec import BudgetConfig, SweepError, load_sweep
from mpcflight.sweep.table import aggregate, format_table

ROOT = Path(__file__).resolve().parents[2]


def test_variants_apply_their_overrides_after_the_fixed_ones_and_name_the_cells() -> None:
    sweep = load_sweep(ROOT / "sweeps" / "gates_table1.yaml")
    runs = sweep.runs()
    assert len(runs) == 2 * 4 * 2 * 5  # smooth x variants x scenarios x trials
    kinds = {}
    for run in runs:
        mission = parse_mission(run.mission_yaml)
        name = run.params["variant"]["name"]
        kinds[name] = mission.controller.type
        assert mission.trajectory.max_speed_mps == 2.0 and mission.end_hold_s == 10.0
        if name != "No MPC":
            w = mission.controller.velocity_mpc
            assert f"({w.w_pos:g}, {w.w_smooth:g})" == name
            assert w.approach == "none" and w.smooth == run.params["controller.velocity_mpc.smooth"]
    assert kinds == {"No MPC": "feedforward", "(0.75, 0.25)": "velocity_mpc", "(0.5, 0.5)": "velocity_mpc",
                     "(0.25, 0.75)": "velocity_mpc"}
    assert {r.cell_id.split("__")[1] for r in runs} == {"variant-NoMPC", "variant-0.750.25", "variant-0.50.5",
                                                        "variant-0.250.75"}
    assert sweep.table_axes() == ("variant", "mission")


@pytest.mark.parametrize("name", ["gates_table2.yaml", "gates_table3.yaml"])
def test_the_other_two_tables_expand_to_valid_missions(name: str) -> None:
    runs = load_sweep(ROOT / "sweeps" / name).runs()
    assert runs and all(parse_mission(r.mission_yaml).controller.type == "velocity_mpc" for r in runs)
    assert {Path(r.mission_yaml.splitlines()[0].split("base mission ")[1]).name for r in runs} == {
        "gates.yaml", "gates_hard.yaml"}


@pytest.mark.parametrize(("variant", "why"), [
    ({"name": "x"}, "expected {name"),
    ({"name": "", "set": {}}, "expected {name"),
    ({"name": "x", "set": {"not a path": 1}}, "not a dotted mission path"),
])
def test_a_malformed_variant_is_refused_with_the_sweep_named(tmp_path: Path, variant: dict, why: str) -> None:
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump({"name": "s", "mission": str(ROOT / "missions" / "gates.yaml"),
                                    "grid": {"variant": [variant]}}))
    with pytest.raises(SweepError, match=why) as exc:
        load_sweep(path)
    assert str(path) in str(exc.value)


def test_two_variants_with_one_name_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.yaml"
    v = {"name": "a", "set": {"controller.rate_hz": 20}}
    path.write_text(yaml.safe_dump({"name": "s", "mission": str(ROOT / "missions" / "gates.yaml"),
                                    "grid": {"variant": [v, {**v, "set": {"controller.rate_hz": 30}}]}}))
    with pytest.raises(SweepError, match="given twice"):
        load_sweep(path)


def _record(row: dict, mission: str, trial: int, global_m: float) -> dict:
    return {"run_id": f"{row['name']}-{mission}-{trial}", "cell_id": f"{row['name']}-{mission}", "trial": trial,
            "params": {"variant": row, "mission": mission}, "controller": "velocity_mpc", "rate_hz": 20.0,
            "horizon_steps": 50, "status": "ok", "global_error_m": global_m, "step_error_m": global_m / 200,
            "completion_time_s": 7.5, "gates_passed": 4}


def test_the_paper_rows_are_printed_beside_each_metric_by_the_row_label() -> None:
    rows = [{"name": n, "set": {}} for n in TABLE_I_003]
    recs = [_record(r, m, t, 10.0 + i + t) for i, r in enumerate(rows) for m in ("easy", "hard") for t in range(2)]
    text = format_table(aggregate(recs, BudgetConfig(), "global_error_m"), "variant", "mission", "t", "003_table1")
    assert "paper 003 Table I (easy)" in " ".join(text.split())
    for i, (name, paper) in enumerate(TABLE_I_003.items()):
        line = next(x for x in text.splitlines() if f" {name} " in x)
        assert f"{10.5 + i:.3f} ± 0.707 | {paper['global_error_m']:.3f}" in line
    step = format_table(aggregate(recs, BudgetConfig(), "step_error_m"), "variant", "mission", "t", "003_table1")
    assert f"| {TABLE_I_003['No MPC']['step_error_m']:.4f}" in step
    # a metric the paper does not have: no paper column; the 004 tables are not looked up for 003's rows
    gates = format_table(aggregate(recs, BudgetConfig(), "gates_passed"), "variant", "mission", "t", "003_table1")
    assert "paper" not in gates and "4.0 ± 0.0" in gates
    assert TABLE_III_003["2"] == TABLE_I_003["(0.75, 0.25)"]  # the paper's best setting is one row of each table


def test_no_span_structure_for_a_horizon_sweep_at_one_rate() -> None:
    """Table II of seed 003 varies the horizon at 20 Hz beside the scenario: the LMPC paper's reading of span
    against error (both rate and horizon varied) is not printed for it."""
    from mpcflight.sweep.table import horizon_structure

    recs = []
    for n in (20, 40, 60, 80, 100):
        for m in ("easy", "hard"):
            rec = _record({"name": "x", "set": {}}, m, 0, float(n))
            rec.update(cell_id=f"{n}-{m}", run_id=f"{n}-{m}-0", horizon_steps=n,
                       params={"controller.horizon_steps": n, "mission": m})
            recs.append(rec)
    assert horizon_structure(aggregate(recs, BudgetConfig(), "global_error_m")) is None
