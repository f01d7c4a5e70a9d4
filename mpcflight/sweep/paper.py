"""The papers' tables a sweep prints beside its own, for comparison, never used to judge it.

Tables I and II of the LMPC/NMPC paper (seed 004): position RMSE [cm], mean ± std over ten Webots trials. Rows
are the control/estimation frequency (Hz), columns the horizon (steps); Table II leaves out the pairs over the
NMPC's computational budget. Tables I-III of seed 003 (velocity MPC through gates): one value per row and metric.
"""

from __future__ import annotations

FREQUENCIES_HZ = (20, 30, 40, 50, 60)

TABLE_I_LMPC: dict[tuple[int, int], tuple[float, float]] = {
    (20, 20): (6.6, 2.1), (20, 30): (3.8, 1.6), (20, 40): (3.5, 1.5), (20, 50): (3.2, 1.4), (20, 60): (3.2, 1.4),
    (20, 70): (3.4, 1.6),
    (30, 20): (11.9, 3.1), (30, 30): (5.5, 1.7), (30, 40): (3.2, 1.2), (30, 50): (2.5, 1.2), (30, 60): (2.4, 1.3),
    (30, 70): (2.3, 1.2),
    (40, 20): (18.1, 4.5), (40, 30): (10.6, 2.9), (40, 40): (5.0, 1.5), (40, 50): (3.1, 1.3), (40, 60): (2.3, 1.2),
    (40, 70): (2.1, 1.1),
    (50, 20): (24.5, 6.1), (50, 30): (13.2, 3.4), (50, 40): (7.7, 2.1), (50, 50): (4.7, 1.4), (50, 60): (3.1, 1.2),
    (50, 70): (2.3, 1.1),
    (60, 20): (30.9, 7.6), (60, 30): (17.5, 4.4), (60, 40): (10.7, 2.9), (60, 50): (6.8, 1.9), (60, 60): (4.5, 1.4),
    (60, 70): (3.1, 1.2),
}

TABLE_II_NMPC: dict[tuple[int, int], tuple[float, float]] = {
    (20, 20): (6.5, 1.9), (20, 30): (3.8, 1.6), (20, 40): (3.6, 1.7),
    (30, 20): (12.0, 3.1), (30, 30): (5.5, 1.7),
    (40, 20): (18.7, 4.5), (40, 30): (10.7, 2.8),
    (50, 20): (25.3, 6.0),
    (60, 20): (32.1, 7.5),
}

PAPER_TABLES: dict[str, tuple[str, dict[tuple[int, int], tuple[float, float]]]] = {
    "table1": ("paper Table I (LMPC)", TABLE_I_LMPC),
    "table2": ("paper Table II (NMPC)", TABLE_II_NMPC),
}


# Seed 003's Tables I-III (Gazebo, hector quadrotor; the easy 4-gate scenario, five runs, no std given: "within
# a 10 % variation margin"). Per row (as the sweep's row axis prints it): global error [m], step error [m],
# "Vel error" [m/s] (a sum over the samples, by its size: see mpcflight.analysis.seed003), flight time [s].
def _rows003(rows: dict[str, tuple[float, float, float, float]]) -> dict[str, dict[str, float]]:
    return {label: dict(zip(("global_error_m", "step_error_m", "velocity_error_sum_mps", "flight_time_s"), v,
                            strict=True)) for label, v in rows.items()}


TABLE_I_003 = _rows003({
    "No MPC": (8.0889, 0.0326, 7.0613, 24.9368),
    "(0.75, 0.25)": (2.4091, 0.0194, 5.3150, 24.9397),
    "(0.5, 0.5)": (5.8632, 0.0469, 7.6018, 25.1042),
    "(0.25, 0.75)": (10.6128, 0.0964, 9.7271, 25.4176),
})
TABLE_II_003 = _rows003({
    "20": (2.3572, 0.0155, 9.1086, 24.7955),
    "40": (2.3564, 0.0166, 8.3000, 24.9747),
    "60": (2.5812, 0.0222, 4.7674, 24.9378),
    "80": (2.9517, 0.0298, 4.7724, 24.9691),
    "100": (3.5227, 0.0424, 6.8287, 24.4751),
})
TABLE_III_003 = _rows003({
    "1": (31.4173, 0.1415, 15.5301, 45.7745),
    "1.5": (6.7631, 0.0430, 8.1169, 31.1102),
    "2": (2.4091, 0.0194, 5.3150, 24.9397),
    "2.5": (2.5891, 0.0223, 8.1924, 22.9216),
})

# name -> (title, row label -> table metric -> value): printed beside the cell of that row, whatever the column
PAPER_ROWS: dict[str, tuple[str, dict[str, dict[str, float]]]] = {
    "003_table1": ("paper 003 Table I (easy)", TABLE_I_003),
    "003_table2": ("paper 003 Table II (easy)", TABLE_II_003),
    "003_table3": ("paper 003 Table III (easy)", TABLE_III_003),
}
PAPER_NAMES = ("none", *PAPER_TABLES, *PAPER_ROWS)
