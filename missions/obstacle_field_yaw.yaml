# Obstacle field (thesis sections 5.3 and 5.4) with the heading as part of the plan:
# missions/obstacle_field.yaml, plus a camera that turns toward the direction of
# travel (at most 90 deg/s, above 0.3 m/s) and, blocked at rest, turns in place to
# the goal heading and +-75 deg to look beside the vehicle before it backs out. The
# collision check then uses the shield facing the capture heading. Over 50 redrawn
# dense worlds it arrives more often than the fixed heading (see docs/results.md).
#
#   depthpilot run missions/obstacle_field_yaw.yaml
mission: obstacle_field
name: dense field, hybrid planner with the heading in the plan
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
  escape: {yaw_follow_speed_m_s: 0.3, yaw_rate_max_deg_s: 90.0, yaw_scan_deg: 75.0}
