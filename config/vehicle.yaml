# LoboDrone v2.0, the final platform of the thesis (Ahmad, UNM 2018, ch. 5):
# QAV250 frame, about 0.9 kg with battery and companion computer, ZED mini facing
# forward. Every value here equals the built-in default; a mission may include this
# file (`vehicle: ../config/vehicle.yaml`) and a copy of it may be edited per airframe.
vehicle:
  name: LoboDrone v2.0
  mass_kg: 0.9                 # thesis: about 0.9 kg all-up
  arm_length_m: 0.125          # QAV250: 250 mm motor-to-motor diagonal
  inertia_kg_m2: [0.0035, 0.0035, 0.0060]  # 250-class quad estimates (point masses at the motors + body box)
  max_thrust_n: 17.66          # twice the weight: PX4's MPC_THR_HOVER 0.5 (hover at half throttle)
  drag_torque_coeff_m: 0.016   # 5-inch props: yaw torque about 1.6 % of thrust per newton
  body_radius_m: 0.17          # half the diagonal with 5-inch props, for truth collision checks
  camera:
    # ZED mini (or RealSense D435) depth stream at 640x360
    width_px: 640
    height_px: 360
    hfov_deg: 90.0             # ZED mini: 90 deg horizontal (then about 59 deg vertical at 16:9)
    min_range_m: 0.1           # ZED mini minimum depth 0.1 m
    max_range_m: 12.0          # trusted range; ZED mini reports up to 15 m, noisy beyond 10-12 m
    rate_hz: 30.0              # depth at 30 Hz (ZED mini offers 15-100 Hz)
    mount_p_B_m: [0.08, 0.0, 0.02]  # lens ahead of and above the body centre
    mount_pitch_deg: 0.0       # level, facing forward (thesis fig. 3.2)
    noise_k_per_m: 0.01        # sigma_z = z^2 * sigma_d / (f * b): 0.2 px / (320 px * 0.063 m)
    hole_fraction: 0.01        # stereo holes in textured scenes
    latency_s: 0.03            # ZED SDK capture-to-depth latency, about one frame
  shield:
    # thesis section 3.2: the square shield ahead of each trajectory point
    psi_x_m: 0.25              # shield plane this far ahead of the point
    psi_y_m: 0.35              # half width: 0.17 m body + props + margin
    psi_z_m: 0.25              # half height
    hole_fill_px: 2            # a stereo hole takes the smallest depth within 2 px; larger holes are obstacles
    cover_radius_m: 0.22       # each square widened until the camera's view through it shows this sphere whole: the body (0.17 m) and 5 cm for tracking (0: the thesis's square)
