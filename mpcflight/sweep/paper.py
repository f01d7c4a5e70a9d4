"""Tables I and II of the LMPC/NMPC paper (seed 004): position RMSE [cm], mean ± std over ten Webots trials.

Rows are the control/estimation frequency (Hz), columns the horizon (steps); Table II leaves out the pairs
over the NMPC's computational budget. Printed beside a sweep's table for comparison, never used to judge it.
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
