"""The paper's LMPC/NMPC crossover, flown on the plant in lockstep with the paper's pairs LMPC {40 Hz, 70} and
NMPC {20 Hz, 30}: the LMPC at least as accurate on a mild Lissajous, the NMPC far better on an aggressive one.
(Table VI's step comparison needs goal tracking without a preview of the step; not reproduced yet.)"""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.commands.compare import fly_row, variant

pytestmark = pytest.mark.slow
MISSIONS = Path(__file__).resolve().parent.parent / "missions"


def _pair(tmp_path: Path, mission: str) -> dict:
    return {c: fly_row(variant(MISSIONS / f"{mission}.yaml", c, tmp_path), c, tmp_path / "logs")
            for c in ("lmpc", "nmpc")}  # fmt: skip


def test_lmpc_at_least_as_accurate_on_lissajous_2(tmp_path):
    rows = _pair(tmp_path, "lissajous_2")
    lmpc, nmpc = rows["lmpc"].rmse_cm, rows["nmpc"].rmse_cm
    assert lmpc is not None and nmpc is not None
    assert lmpc <= 1.2 * nmpc, (lmpc, nmpc)  # "at least as accurate", within run-to-run noise of a few mm
    assert lmpc < 3.0


def test_nmpc_far_better_on_lissajous_4(tmp_path):
    rows = _pair(tmp_path, "lissajous_4")
    lmpc, nmpc = rows["lmpc"].rmse_cm, rows["nmpc"].rmse_cm
    assert nmpc is not None and nmpc < 3.0
    assert lmpc is None or lmpc > 2.0 * nmpc, (lmpc, nmpc)
