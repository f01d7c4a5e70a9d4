# A 2 x 2 sweep of 3 s tracks: checks the machinery in about a minute (CI flies a copy of this).
name: smoke
mission: missions/lissajous_table1.yaml
trials: 1
set:
  controller.type: lmpc
  controller.reference_mode: position
  trajectory.duration_s: 3.0
  start_hold_s: 0.5
grid:
  controller.rate_hz: [20, 60]
  controller.horizon_steps: [20, 60]
paper: table1
