# Dense obstacle field: the default world of the obstacle_field mission (thesis 5.3).
#
# Start (0, 0, 1.5), goal plane x = 20. 40 cylinders and boxes drawn from seed 7
# between x = 3 and x = 17, |y| <= 5 (0.29 obstacles per square metre). The straight
# line to the goal collides, but a way through the field stays open for the
# 0.35 m-half-width shield (tests/unit/test_world.py checks both with a grid search).
# The clear radius keeps 1.5 m around start and goal free when the mission passes
# them to World.from_config(cfg, start_W, goal_W).
bounds_min_W_m: [-5.0, -10.0, 0.0]
bounds_max_W_m: [30.0, 10.0, 8.0]
random_fields:
  - seed: 7
    count: 40
    kinds: [cylinder, box]
    radius_range_m: [0.2, 0.4]     # cylinder radius, or half the side of a square box
    height_range_m: [3.0, 5.0]     # taller than the cruise altitude: around, not over
    region_min_W_m: [3.0, -5.0]
    region_max_W_m: [17.0, 5.0]
    clear_radius_m: 1.5
