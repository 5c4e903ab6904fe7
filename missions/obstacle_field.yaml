# Obstacle field (thesis sections 5.3 and 5.4): cross a dense random field to the
# goal plane x = 20 m with the hybrid planner (set `planner: {kind: apf}` for the
# artificial-potential-field baseline of section 5.5).
#
# The straight line from the start to the goal plane collides with the field (see
# worlds/dense_field.yaml); the planner switches to ESCAPE in front of each obstacle
# and back to GOAL as soon as the checked GOAL rollout is free (or where it passes
# the escape point). The default escape search (8 directions, 4 planes, ranked toward
# the goal line, with margins and a memory of dead ends) crosses this field; the
# thesis's 4-direction search gets stuck in it (Fig. 5.13). The heading is part of
# the plan: the camera turns toward the direction of travel (above 0.3 m/s, at most
# 90 deg/s) and, blocked at rest, turns in place to look beside the vehicle before
# it backs out along the path it came (missions/obstacle_field_fixed_heading.yaml
# keeps the camera facing +x). Once blocked at rest, the GOAL law follows a route to
# the goal plane round a map of every return seen near the cruise altitude, until it
# is 3 m closer to the goal (planner.route). From rest the GOAL law's aim climbs no
# steeper than 3 deg (escape.near_climb_deg), so that the rollout stays in the
# camera's vertical view; a way on from rest that leaves more than 15 deg off the
# heading is faced first, by a turn in place (escape.face_from_rest_deg). ESCAPE is
# left at any frame at which the way to the goal is checked free, and an escape
# point is passed, not stopped at: the ESCAPE law aims 1 m beyond it and leaves
# ESCAPE where it passes (escape.pass_carry_m). The goal is
# reached on or past the plane, at rest: near it the GOAL law aims beyond the plane,
# so that it is crossed at cruise and stopped on, not crept up to (planner.arrival).
# Every rollout is checked in the current depth frame, against a 3 s memory of its
# returns, and, where the frame cannot show a sample (the drag pitches the camera
# down at cruise, a turn takes a rollout out of its side), in the frames of the last
# 3 s (planner.views): space one of them showed free counts free.
# `planner: {escape: {turn_aim_deg: [15.0, 30.0, 45.0]}}` flies a predicted
# collision past in GOAL toward the aim turned by one of those angles, before an
# escape point is searched: shorter flights at 3-6 m/s, not fewer contacts there
# (off by default; docs/results.md, "Turned aims, and 60 worlds at speed").
# `planner: {flown: {enabled: true}}` checks the path the vehicle is predicted to
# fly from its own state (PX4's loop, app/planning/loop.py), not the plan alone:
# as many contacts at 4-6 m/s, slower there (off by default; docs/results.md,
# "The path flown, checked").
# To fly the thesis's:
#   planner: {escape: {directions: 4, planes: 1, goal_line_weight: 0.0, memory_s: 0.0,
#                      margin_steps: 0, margin_planes: 0, exit_when_goal_free: false, backout_m: 0.0,
#                      yaw_follow_speed_m_s: 0.0, yaw_scan_deg: 0.0, face_from_rest_deg: 0.0,
#                      near_climb_deg: 0.0, pass_carry_m: 0.0},
#            point_memory: {enabled: false}, views: {enabled: false}, route: {enabled: false},
#            arrival: {at_cruise: false}}
#
#   depthpilot check missions/obstacle_field.yaml
#   depthpilot run missions/obstacle_field.yaml
mission: obstacle_field
name: dense field, hybrid planner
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
