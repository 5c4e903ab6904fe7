# One thin tall obstacle on the straight line to the goal: pass around it (thesis 5.4).
#
# A 0.3 m-wide pole 6 m tall at x = 8, just left of the line y = 0; it reaches the
# top of the world bounds, so the only way is sideways.
bounds_min_W_m: [-5.0, -10.0, 0.0]
bounds_max_W_m: [30.0, 10.0, 6.0]
obstacles:
  - kind: cylinder
    center_xy_W_m: [8.0, 0.1]
    radius_m: 0.15
    height_m: 6.0
