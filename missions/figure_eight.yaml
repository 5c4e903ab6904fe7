# Figure eight (thesis section 5.1, Fig. 5.1): two laps of a 6 m x 3 m Lissajous
# eight at 2.5 m, 17 s a lap: peak speed 1.57 m/s at the crossing.
#
# With lag_compensation the flown path, not the setpoint, follows the reference:
# PX4's closed loop (its default gains, with drag, attitude lag and dead time
# identified from telemetry on the way to the start) is inverted at the eight's
# harmonics, and the second lap learns from the first. Without it PX4 flies the
# eight about half a second late (RMSE about 0.6 m).
#
#   depthpilot check missions/figure_eight.yaml
#   depthpilot run missions/figure_eight.yaml
mission: figure_eight
name: 6 x 3 m figure eight at 1.57 m/s peak
takeoff_altitude_m: 2.5
timeout_s: 150.0
center_W_m: [0.0, 0.0, 2.5]
size_x_m: 6.0
size_y_m: 3.0
period_s: 17.0
laps: 2
lag_compensation: true
hover_before_s: 1.0
geofence_min_W_m: [-10.0, -10.0, 0.0]
geofence_max_W_m: [10.0, 10.0, 6.0]
