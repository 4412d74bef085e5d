# AL-iLQR trajectory tracking (Table II of the paper).
/**:
  ros__parameters:
    realtime: false                   # the tracker node: fly the latest plan from where the vehicle is (bringup sets it)
    resend_after_s: 2.0               # realtime: ask the planner again after this long without an answer [s, wall]
    tracker:
      position_weight: 5.0            # Q diagonal, states 1..3
      other_state_weight: 1.0         # Q diagonal, states 4..12
      final_position_weight: 100.0    # Q_T diagonal, states 1..3
      final_other_state_weight: 10.0  # Q_T diagonal, states 4..12
      control_weight: 1.0             # R = I_4
      # Table II's "maximum # of path segments: 3" and "points per meter resampled to: 10" shape
      # the reference of the paper's AL-iLQR baseline, an A* path resampled at 10 points/m. Our
      # tracker follows the SCP plan instead, one reference state per control step (dt), so
      # neither has anything to set here.
      # Not in the paper:
      horizon_steps: 40               # receding horizon [control steps]
      max_iterations: 3               # iLQR iterations per AL outer iteration, per control step (warm-started)
      max_outer_iterations: 2         # AL outer iterations per control step
      penalty_initial: 1.0
      penalty_scaling: 10.0
      constraint_tolerance: 1.0e-4
    # When the safety controller re-plans (core/control/safety.py; not in the paper).
    replanning:
      replan_error_m: 1.0              # re-plan when the position is this far from the reference [m]
      min_replan_interval_s: 1.0       # at most one tracking-error re-plan per this interval [s]
      hover_retry_interval_s: 2.0      # after a failed plan, hover here and plan again after this long [s]
      hover_retry_max_interval_s: 16.0 # the wait doubles after each failed retry, up to this [s]
      brake_deceleration: 4.0          # a hover taken up at speed brakes straight ahead at this deceleration [m/s^2]
      hover_margin_m: 0.2              # the hover after a refused plan moves up the SDF's gradient to this far beyond r from rock [m]
      hover_backoff_max_m: 1.0         # by at most this much [m] (0: it stays where it comes to rest)
    # Righting a tumbling vehicle on its rotation before the tracker takes it on
    # (core/control/righting.py; not in the paper): AL-iLQR's Euler-angle model is singular at 90 degrees of pitch.
    righting:
      engage_tilt_rad: 1.2             # right the vehicle above this tilt [rad] (about 69 degrees; 0: never)
      release_tilt_rad: 0.35           # hand back to the tracker once the thrust axis is within this of the law's [rad] ...
      release_rate: 1.5                # ... with the roll and pitch rates below this [rad/s]; it then re-plans
      max_rate: 12.0                   # largest roll or pitch rate asked for [rad/s]
      rate_braking_share: 0.5          # share of the rotors' largest angular acceleration the rate plan brakes with
      rate_gain: 25.0                  # rate loop gain [1/s]
      velocity_gain: 1.0               # brakes the velocity while righting, a = -velocity_gain v [1/s] ...
      brake_acceleration: 4.0          # ... at most this hard [m/s^2]
