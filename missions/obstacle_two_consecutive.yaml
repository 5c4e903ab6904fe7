# Two obstacles, each blocking the straight line to the goal (thesis 5.4): a box
# slightly left of the line at x = 6, then a cylinder slightly right of it at x = 11.
# After the first escape the planner returns toward the goal line and escapes again.
#
# The straight line from the start to the goal plane collides (see worlds/two_consecutive.yaml;
# tests/unit/test_obstacle_scenarios.py checks it, and that the flight succeeds).
#
#   depthpilot check missions/obstacle_two_consecutive.yaml
#   depthpilot run missions/obstacle_two_consecutive.yaml
mission: obstacle_field
name: two consecutive obstacles, hybrid planner
world: worlds/two_consecutive.yaml
takeoff_altitude_m: 1.5
timeout_s: 120.0
start_W_m: [0.0, 0.0, 1.5]
goal_x_m: 16.0
goal_y_m: 0.0
cruise_altitude_m: 1.5
geofence_min_W_m: [-5.0, -10.0, 0.0]
geofence_max_W_m: [30.0, 10.0, 6.0]
planner:
  kind: hybrid
  t_s_s: 0.02          # setpoints at 50 Hz
  t_h_s: 1.0           # T_h: the patch kept
  t_safety_s: 0.9      # T_safety: the checked tail to brake in
