# AL-iLQR trajectory tracking (Table II of the paper).
/**:
  ros__parameters:
    tracker:
      position_weight: 5.0            # Q diagonal, states 1..3
      other_state_weight: 1.0         # Q diagonal, states 4..12
      final_position_weight: 100.0    # Q_T diagonal, states 1..3
      final_other_state_weight: 10.0  # Q_T diagonal, states 4..12
      control_weight: 1.0             # R = I_4
      max_path_segments: 3
      points_per_meter: 10.0
      # Not in the paper:
      horizon_steps: 40               # receding horizon [control steps]
      max_iterations: 10              # iLQR iterations per AL outer iteration
      max_outer_iterations: 5
      penalty_initial: 1.0
      penalty_scaling: 10.0
      constraint_tolerance: 1.0e-4
