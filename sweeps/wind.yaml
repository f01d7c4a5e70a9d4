# Wind against horizon on the paper's Lissajous (2): does a longer horizon help against a steady wind?
#   mpcflight sweep sweeps/wind.yaml --trials 2
name: wind
mission: ../missions/lissajous_2.yaml
trials: 3
set:
  controller.type: lmpc
  start_hold_s: 1.0
  end_hold_s: 0.0
  land: false
  plant.mismatch: {mass_scale: 1.1, drag_scale: 1.1}
grid:
  plant.wind.mean_ned_mps: [[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [1.2, 0.0, 0.0]]
  controller.horizon_steps: [30, 70]
table: {rows: plant.wind.mean_ned_mps, cols: controller.horizon_steps}
