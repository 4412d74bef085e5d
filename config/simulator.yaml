# Simulator node (underground_ros/ros/nodes/simulator.py). ROS 2 params-file layout; the node
# also loads config/quadrotor.yaml. Task rules are the paper's (docs/DESIGN.md "Task and metrics").
/**:
  ros__parameters:
    use_sim_time: true
    rules:
      goal_tolerance_radii: 0.5   # success radius r/2
      hold_s: 3.0                 # stay inside it this long [s]
      time_limit_s: 300.0         # sim-time limit of a flight [s]
    start: [.nan, .nan, .nan]     # [m; map frame]; NaN = the world's default start (its stored task 0)
    world: ""
    realtime: false               # lock-step by default (deterministic whatever the CPU)
    resend_after_s: 2.0           # lock-step: re-publish a step's odometry after this long without a command [s, wall]
    command_timeout_s: 0.5        # realtime: hover when the latest command is older than this [s, sim]
    realtime_start_delay_s: 0.5   # realtime: a flight begun while the vehicle waits starts this long after its goal [s, sim]
    feedback_period_s: 0.25       # sim time between two feedback messages of the fly-to-goal action [s, sim]
    ground_goals_keep_altitude: false  # a /goal_pose goal at z = 0 (RViz's 2D Goal Pose) flies at the current altitude
