# Settings every node of the graph shares (bringup passes this file to each node first).
/**:
  ros__parameters:
    use_sim_time: true
    diagnostics_period_s: 1.0   # /diagnostics report period [s, wall clock]
    run_id: ""                  # the graph's run token on rotor commands ('' = any); bringup sets a fresh one
    executor: events            # events (rclpy C++ EventsExecutor, faster) or single_threaded
