# One low wide obstacle across the path: pass over it (thesis 5.4).
#
# A wall 12 m wide (|y| <= 6), 0.6 m deep and 1.8 m tall at x = 8. At the 1.5 m cruise
# altitude the shield (+-0.25 m) hits it; going around means 6 m sideways, going over
# means climbing about 0.6 m.
bounds_min_W_m: [-5.0, -10.0, 0.0]
bounds_max_W_m: [30.0, 10.0, 6.0]
obstacles:
  - kind: box
    center_W_m: [8.0, 0.0, 0.9]
    size_m: [0.6, 12.0, 1.8]
