# The time-based side of issue 17's comparison: the NMPC flying the room's figure-eight path (missions/
# figure_eight_path.yaml, the geometry MPCC flies in sweeps/mpcc_beta.yaml) at constant speeds along it. The recipe
# finds 1.8 m/s the fastest feasible (`mpcflight plan`: PFM_NMPC 5.7 % at 1.8, -1.8 % at 1.9 m/s, where the lobes'
# centripetal acceleration leaves the NMPC's tilt set). Same lap time and contour error definitions as MPCC's
# (docs/logs.md, "Path metrics"), so the two tables read side by side (docs/mpcc.md, "Against the NMPC").
#   mpcflight sweep sweeps/figure_eight_nmpc.yaml            # 5 flights
name: figure_eight_nmpc
description: "NMPC on the figure-eight path at constant speeds: lap time against contour error"
mission: ../missions/figure_eight_path.yaml
trials: 1
set:
  end_hold_s: 1.0
  land: false
grid:
  trajectory.speed_mps: [1.6, 1.7, 1.8, 1.9, 2.0]
  controller.type: [nmpc]
table:
  rows: trajectory.speed_mps
  cols: controller.type
  metric: lap_time_s
  also: [contour_mean_cm, contour_std_cm, contour_max_cm]
