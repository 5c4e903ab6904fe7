# One thin tall pole just left of the straight line to the goal (thesis 5.4): the
# planner escapes sideways around it (the pole reaches the top of the world).
#
# The straight line from the start to the goal plane collides (see worlds/thin_tall.yaml;
# tests/unit/test_obstacle_scenarios.py checks it, and that the flight succeeds).
#
#   depthpilot check missions/obstacle_thin_tall.yaml
#   depthpilot run missions/obstacle_thin_tall.yaml
mission: obstacle_field
name: thin tall obstacle, hybrid planner
world: worlds/thin_tall.yaml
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
