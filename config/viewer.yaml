# Live viewer node (underground_ros/ros/nodes/viewer.py): a Foxglove WebSocket server; bringup --viewer starts it.
/**:
  ros__parameters:
    use_sim_time: true      # messages go out with sim log times, as in a bag
    host: 127.0.0.1         # 0.0.0.0 opens it to the network (anyone who reaches the port sees the flight)
    port: 8765              # bringup --viewer-port N overrides; 0 = any free port
    topics:                 # offered to viewers once each has a publisher
      - /quadrotor/odom
      - /map/cloud
      - /planner/path
      - /planner/corridor
      - /planner/trajectory
      - /controller/learned/rollouts
      - /controller/mppi/rollouts
      - /ood/score
      - /supervisor/mode
      - /task/status
      - /tf
      - /tf_static
    discovery_period_s: 0.5 # how often to look for the topics' publishers [s, wall]
