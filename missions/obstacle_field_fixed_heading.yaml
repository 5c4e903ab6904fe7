# Obstacle field (thesis sections 5.3 and 5.4) at a fixed heading: the camera faces
# +x (toward the goal plane) all the way, as in the thesis, with the extended escape
# search, the checked stop, the point memory and the back-outs of the default
# planner. Over 50 redrawn dense worlds it arrives less often than the default, which
# turns the camera (see docs/results.md).
#
#   depthpilot run missions/obstacle_field_fixed_heading.yaml
mission: obstacle_field
name: dense field, hybrid planner at a fixed heading
world: worlds/dense_field.yaml
takeoff_altitude_m: 1.5
timeout_s: 180.0
start_W_m: [0.0, 0.0, 1.5]
goal_x_m: 20.0
goal_y_m: 0.0
cruise_altitude_m: 1.5
geofence_min_W_m: [-5.0, -10.0, 0.0]
geofence_max_W_m: [30.0, 10.0, 8.0]
planner:
  kind: hybrid
  t_s_s: 0.02          # setpoints at 50 Hz
  t_h_s: 1.0           # T_h: the patch kept
  t_safety_s: 0.9      # T_safety: the checked tail to brake in
  escape: {yaw_follow_speed_m_s: 0.0, yaw_scan_deg: 0.0}
