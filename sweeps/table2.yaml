# Table II of the LMPC/NMPC paper: the same grid for the NMPC (paper: 20-60 Hz x 20-40 steps; the pairs over
# the budget are dashes there and are marked here). Needs the NMPC in the companion (controller.type nmpc);
# until it is wired into the flight the report notes which controller actually flew.
name: table2
description: "NMPC RMSE over frequency (20-60 Hz) x horizon (20-40 steps), the paper's Table II"
mission: missions/lissajous_table1.yaml
trials: 10
trial_seeds: [plant.seed, seed]
set:
  controller.type: nmpc
  controller.reference_mode: position
  plant.mismatch: {mass_scale: 1.1, drag_scale: 1.1}
grid:
  controller.rate_hz: [20, 30, 40, 50, 60]
  controller.horizon_steps: [20, 30, 40]
budget: {fraction: 0.6, statistic: mean}
table: {rows: controller.rate_hz, cols: controller.horizon_steps, metric: rmse_cm}
paper: table2
