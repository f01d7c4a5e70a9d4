# The time-based side of issue 17's comparison at the figure-eight's own timing: the NMPC flying the room's
# figure-eight (missions/figure_eight_mpcc.yaml's geometry) as the Lissajous x = 1.5 sin(wt), y = 0.5 sin(2wt), whose
# speed is highest at the crossing and lowest at the lobes (closer to time-optimal than a constant speed along the
# path, sweeps/figure_eight_nmpc.yaml). Same lap time and contour error definitions as MPCC's (docs/logs.md).
#   mpcflight sweep sweeps/figure_eight_timing.yaml          # 4 flights
name: figure_eight_timing
description: 'NMPC on the figure-eight at its own Lissajous timing (fastest at the crossing, slowest at the lobes): lap time
  against contour error'
mission: ../missions/figure_eight_mpcc.yaml
trials: 1
set:
  controller.type: nmpc
  end_hold_s: 1.0
  land: false
grid:
  variant:
  - name: period 3.2 s
    set:
      trajectory.omega_radps:
      - 1.9634954085
      - 3.926990817
      - 0.0
      trajectory.duration_s: 3.2
  - name: period 3.5 s
    set:
      trajectory.omega_radps:
      - 1.7951958021
      - 3.5903916041
      - 0.0
      trajectory.duration_s: 3.5
  - name: period 4 s
    set:
      trajectory.omega_radps:
      - 1.5707963268
      - 3.1415926536
      - 0.0
      trajectory.duration_s: 4.0
  - name: period 4.56 s
    set:
      trajectory.omega_radps:
      - 1.3778915147
      - 2.7557830295
      - 0.0
      trajectory.duration_s: 4.56
table:
  rows: variant
  metric: lap_time_s
  also:
  - contour_mean_cm
  - contour_std_cm
  - contour_max_cm
