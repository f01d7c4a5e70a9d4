# Table I of the LMPC/NMPC paper: LMPC position RMSE over frequency x horizon, ten trials per pair, on the
# sized-down Lissajous (2) of missions/lissajous_table1.yaml with a 10 % mass and drag mismatch.
#   mpcflight sweep sweeps/table1.yaml                 # 30 cells x 10 trials on every core
#   mpcflight sweep sweeps/table1.yaml --trials 3      # a quicker look
name: table1
description: "LMPC RMSE over frequency (20-60 Hz) x horizon (20-70 steps), the paper's Table I"
mission: missions/lissajous_table1.yaml
trials: 10
trial_seeds: [plant.seed, seed]
set:
  controller.type: lmpc
  controller.reference_mode: position   # the paper's implementation: position reference only
  plant.mismatch: {mass_scale: 1.1, drag_scale: 1.1}
grid:
  controller.rate_hz: [20, 30, 40, 50, 60]
  controller.horizon_steps: [20, 30, 40, 50, 60, 70]
budget: {fraction: 0.6, statistic: mean}  # the paper kept pairs using under 60 % of the CPU budget
table: {rows: controller.rate_hz, cols: controller.horizon_steps, metric: rmse_cm}
paper: table1
