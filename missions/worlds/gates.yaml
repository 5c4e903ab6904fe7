# Three square gates for the square_gates mission (thesis 5.2).
#
# The mission believes the gates are at their nominal poses, facing +x:
#   gate 1 (4, 0, 1.5) yaw 0, gate 2 (8, 0, 1.5) yaw 0, gate 3 (12, 0, 1.5) yaw 0,
# each within 0.5 m and 15 deg. Here they really are displaced by 0.37 m / 10 deg,
# 0.42 m / -12 deg and 0.44 m / 15 deg. Inner opening 1.2 m, frame 0.1 m wide and
# 0.05 m deep, each on two posts down to the ground.
bounds_min_W_m: [-5.0, -10.0, 0.0]
bounds_max_W_m: [30.0, 10.0, 6.0]
obstacles:
  - kind: gate
    center_W_m: [4.2, 0.3, 1.6]
    yaw_deg: 10.0
    inner_size_m: 1.2
    frame_width_m: 0.1
    depth_m: 0.05
  - kind: gate
    center_W_m: [7.8, -0.35, 1.4]
    yaw_deg: -12.0
    inner_size_m: 1.2
    frame_width_m: 0.1
    depth_m: 0.05
  - kind: gate
    center_W_m: [12.3, 0.25, 1.7]
    yaw_deg: 15.0
    inner_size_m: 1.2
    frame_width_m: 0.1
    depth_m: 0.05
