# Two consecutive obstacles, each blocking the straight line to the goal (thesis 5.4).
#
# A box slightly left of the line at x = 6, then a cylinder slightly right of it at
# x = 11: after escaping the first, the planner must escape again the other way.
bounds_min_W_m: [-5.0, -10.0, 0.0]
bounds_max_W_m: [30.0, 10.0, 6.0]
obstacles:
  - kind: box
    center_W_m: [6.0, 0.4, 1.5]
    size_m: [0.5, 1.5, 3.0]        # y from -0.35 to 1.15, up to 3 m
  - kind: cylinder
    center_xy_W_m: [11.0, -0.3]
    radius_m: 0.5
    height_m: 4.0
