# Safety planner: A* on the radius-dilated map, sphere corridor, SCP (Table II of the paper).
/**:
  ros__parameters:
    path_stride: 4                   # the planner node shows every n-th plan step on /planner/path
    niceness: 10                     # the planner process's nice value: a plan must not take the CPU from the control loop
    scp:
      state_trust_radius: 1.0        # r_s
      state_trust_decay: 0.95        # gamma_s
      control_trust_radius: 1.0      # r_c
      control_trust_decay: 0.95      # gamma_c
      max_dynamics_slack: 1.0        # xi_dyn_max
      max_dynamics_slack_decay: 0.5  # gamma_dyn
      navigation_sigma: 50.0         # sigma
      min_improvement: 0.01          # stop when J improves by less than this fraction of J
      weight_distance: 0.1           # w_dist
      weight_control: 0.1            # w_ctrl
      weight_navigation: 0.01        # w_nav
      weight_dynamics: 100.0         # w_dyn
      # Not in the paper:
      max_iterations: 30             # cap on SCP iterations
      cruise_speed: 2.0              # [m/s] sets the horizon T from the A* path length
      knot_substeps: 4               # model steps between SCP knots (knots 0.1 s apart)
      min_knots: 40
      max_knots: 600
      horizon_quantum: 25            # T rounded up to a multiple, so compiled problems are re-used
      astar_margin: 0.2              # [m] extra A* clearance beyond r where the map allows (else none)
      corridor_buffer: 0.05          # [m] spheres stop short of the dilated rock (smooth-max tolerance)
      refused_plan_retries: 2        # a refused plan (not converged, or within r of rock) is solved again, up to this many times,
      refused_plan_buffer_step: 0.05 # [m] each time in a corridor this much further from the rock
      dynamics_tolerance: 0.05       # largest true knot defect of a converged plan (state units)
      max_speed: 3.0                 # [m/s] bound on each velocity component of the plan
      max_tilt_rad: 0.5              # [rad] bound on roll and pitch of the plan
      limit_relax_knots: 20          # a faster start relaxes the bounds over this many knots (2 s)
