# Square gates (thesis section 5.2): fly through three gates found in depth.
#
# The gates are where the mission believes them to be only to within 0.5 m and
# 15 deg (the world file places them up to 0.44 m / 15 deg away). For each gate the
# vehicle flies to a viewing point 3 m in front of the believed gate, detects the
# opening in the depth image, centres it by image-space P-control to within
# align_tolerance_px (Delta), then flies straight through.
#
#   depthpilot check missions/square_gates.yaml
#   depthpilot run missions/square_gates.yaml
mission: square_gates
name: three gates, poses known to 0.5 m / 15 deg
world: worlds/gates.yaml
takeoff_altitude_m: 1.5
timeout_s: 180.0
geofence_min_W_m: [-5.0, -10.0, 0.0]
geofence_max_W_m: [30.0, 10.0, 6.0]
gates:
  - center_W_m: [4.0, 0.0, 1.5]
    yaw_deg: 0.0
    inner_size_m: 1.2
    position_uncertainty_m: 0.5
    yaw_uncertainty_deg: 15.0
  - center_W_m: [8.0, 0.0, 1.5]
    yaw_deg: 0.0
    inner_size_m: 1.2
    position_uncertainty_m: 0.5
    yaw_uncertainty_deg: 15.0
  - center_W_m: [12.0, 0.0, 1.5]
    yaw_deg: 0.0
    inner_size_m: 1.2
    position_uncertainty_m: 0.5
    yaw_uncertainty_deg: 15.0
view_distance_m: 2.5        # viewing point this far in front of the believed gate
align_tolerance_px: 12.0    # Delta: image centre within this of the gate centre
align_gain_m_s_per_px: 0.004
pass_speed_m_s: 1.0
pass_beyond_m: 1.0
depth_window_m: 1.5
