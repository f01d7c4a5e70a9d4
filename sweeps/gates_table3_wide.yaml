# Seed 003's Table III on the two gate scenarios scaled three times across (x, y; heights as they are): the
# paper's course (a 25 s flight at up to 2 m/s) is larger than our room, where the gates timed for 2 m/s never
# reach a box of 1.5 m/s (sweeps/gates_table3.yaml). Here the trajectory runs at its 2 m/s on the straights, so the
# box binds and a slow bound makes the vehicle fall behind and complete late, as in the paper's table.
#   mpcflight sweep sweeps/gates_table3_wide.yaml            # 80 flights
name: gates_table3_wide
description: Seed 003 Table III on the gates scaled 3x across (the paper's course is larger than our room)
mission: ../missions/gates.yaml
trials: 5
set:
  controller.type: velocity_mpc
  controller.velocity_mpc.approach: none
  trajectory.max_speed_mps: 2.0
  trajectory.max_acc_mps2: 2.0
  end_hold_s: 20.0
  land: false
  plant.wind.gusts:
    sigma_uvw_mps:
    - 0.3
    - 0.3
    - 0.15
    length_uvw_m:
    - 10.0
    - 10.0
    - 5.0
grid:
  controller.velocity_mpc.smooth:
  - size
  - change
  controller.velocity_mpc.v_max_mps:
  - 1.0
  - 1.5
  - 2.0
  - 2.5
  variant:
  - name: easy, 3x
    set:
      trajectory.start_enu_m:
      - -3.3
      - -3.3
      - 1.2
      trajectory.gates:
      - centre_enu_m:
        - 0.0
        - -3.3
        - 1.3
        yaw_rad: 0.0
      - centre_enu_m:
        - 3.3
        - 0.0
        - 1.6
        yaw_rad: 1.5707963268
      - centre_enu_m:
        - 0.0
        - 3.3
        - 1.3
        yaw_rad: 3.1415926536
      - centre_enu_m:
        - -3.3
        - 0.0
        - 1.0
        yaw_rad: -1.5707963268
  - name: hard, 3x
    set:
      trajectory.start_enu_m:
      - -3.3
      - -3.3
      - 1.2
      trajectory.gates:
      - centre_enu_m:
        - 0.0
        - -3.3
        - 1.0
        yaw_rad: 0.0
      - centre_enu_m:
        - 3.3
        - -0.9
        - 1.8
        yaw_rad: 1.5707963268
      - centre_enu_m:
        - 0.6
        - 1.2
        - 1.3
        yaw_rad: 3.1415926536
      - centre_enu_m:
        - -1.8
        - 3.3
        - 1.8
        yaw_rad: 3.1415926536
      - centre_enu_m:
        - -3.3
        - 0.0
        - 1.0
        yaw_rad: -1.5707963268
table:
  rows: controller.velocity_mpc.v_max_mps
  cols: variant
  metric: global_error_m
  also:
  - step_error_m
  - velocity_error_sum_mps
  - flight_time_s
  - gates_passed
  - rmse_cm
paper: 003_table3
