# Gaussian MPPI baseline (paper III-A, Algorithm 1, Table II) and the trajectory cost shared by
# MPPI, FlowMPPI and training. ROS 2 params-file layout; the core reads `mppi` and `cost`.
/**:
  ros__parameters:
    # The MPPI and FlowMPPI nodes (both read this file): the run's seed, as fly.py --seed, and
    # torch's thread count (0 = torch's default).
    seed: 0
    torch_threads: 0
    mppi:
      samples: 1024            # K (Table II)
      horizon: 50              # H (Table II): 1.25 s at dt = 0.025 s
      temperature: 20.0        # lambda (Table II), used as softmax(-(C - min C) / lambda) (see mppi.py)
      variance_fraction: 0.25  # proposal variance = (u_max - u_min) / 4 (III-A)
      settle_radius: 0.5       # not in the paper: within this distance of the goal [m] the variance is
      settle_variance_fraction: 0.02  # this fraction (sigma 0.28): at sigma 1 a hover on a goal 2r from rock settled 0.32 m off it
    # Not in the paper (it gives no cost weights). Scale chosen for lambda = 20: being 1 m closer
    # to the goal for the whole horizon is worth 500, a step in rock 3000. Weaker goal weights
    # (1-3 per m) left the averaged sequence too flat to beat the downward bias of clamping
    # samples at u_max (hover 2.45 is off-centre in [0, 4]): the vehicle sagged 2 m below the goal.
    cost:
      goal_weight: 10.0          # w_goal [1/m] per step
      goal_smoothing: 0.05      # eps [m]
      stop_radius: 1.0          # R_stop [m]
      velocity_weight: 0.5      # w_vel [s^2/m^2] per step, near the goal
      attitude_weight: 1.0     # w_att [1/rad^2] per step, near the goal
      angular_rate_weight: 0.15 # w_rate [s^2/rad^2] per step, near the goal
      yaw_rate_weight: 0.0      # w_yaw [s^2/rad^2] per step on (|w_z| - w_free)^2, everywhere: 0 = off
      yaw_rate_free: 1.0        # w_free [rad/s]
      tilt_weight: 0.0          # w_tilt [-] per step on (cos theta_max - cos tilt)^2, everywhere: 0 = off
      tilt_limit: 1.0           # theta_max [rad]
      # The goal term and the speed terms. The cost before the geodesic goal and the braking
      # term, for measuring what each change does: goal_term: euclidean, max_speed: 2.0,
      # brake_weight: 0.0 (docs/EXPERIMENTS.md says which results were flown with which).
      goal_term: geodesic       # geodesic (Euclidean + the detour through free space) or euclidean
      geodesic_stride: 2        # nodes of the geodesic search every 2 voxels (0.4 m on a 0.2 m map)
      max_speed: 6.0            # v_max [m/s]: a plain limit, the paper's fastest mean speed was 6.6 m/s
      speed_weight: 3.0         # w_spd [s^2/m^2] per step, on (|v| - v_max)^2
      brake_weight: 50.0        # w_brk [1/m^2] per step, on the shortfall of room to stop (0 = off)
      brake_acceleration: 4.0   # a_brk [m/s^2]: a quarter of full thrust's 16 m/s^2, leaving attitude authority
      reaction_time: 0.2        # t_react [s]: tilting to brake takes about this long
      brake_lookahead: false    # also charge rock at the stopping point straight ahead
      collision_cost: 3000.0  # W_col per step with sdf <= r
      barrier_margin: 0.3       # delta [m] of clearance beyond r
      goal_relative_barrier: true  # the margin is at most the goal's clearance beyond r (at least 0.05 m), so the goal's hover costs no barrier
      barrier_weight: 60.0     # w_bar per step at contact
      control_weight: 0.03     # w_u per rotor and step, on (u - u_hover)^2
