# Seed 000's trade-off, swept: the progress reward beta (controller.mpcc.progress_reward) against the contour
# weight q_contour, on the figure-eight flown three laps by MPCC. A larger beta flies faster (shorter laps) and
# cuts the lobes wider (larger contour error); a larger q_contour pulls it back onto the path. The table is the
# lap time; the contour error's mean, std and max follow as tables of the same cells (docs/sweeps.md).
#   mpcflight sweep sweeps/mpcc_beta.yaml                    # 18 flights
#   mpcflight sweep sweeps/mpcc_beta.yaml --grid beta=10,40 --grid q_contour=2000
name: mpcc_beta
description: "MPCC progress reward x contour weight on the figure-eight: lap time against contour error"
mission: ../missions/figure_eight_mpcc.yaml
trials: 1
set:
  # the progress speed's cap (3 m/s, the default) is above what the lobes allow (`mpcflight plan`:
  # v_max = sqrt(a_lat / kappa) is 1.9 m/s there), so that beta, not the cap, sets the pace
  end_hold_s: 1.0
  land: false
grid:
  controller.mpcc.progress_reward: [1, 2, 5, 10, 20, 40]
  controller.mpcc.q_contour: [500, 2000, 5000]
table:
  rows: controller.mpcc.progress_reward
  cols: controller.mpcc.q_contour
  metric: lap_time_s
  also: [contour_mean_cm, contour_std_cm, contour_max_cm]
