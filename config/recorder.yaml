# Recorder node (underground_ros/ros/nodes/recorder.py); bringup passes path, world, controller.
/**:
  ros__parameters:
    use_sim_time: true      # log times in sim time, like `ros2 bag record --use-sim-time`
    path: ""                # the bag folder to create
    split_mb: 512.0         # start a new MCAP file past this size [MB]; 0 = never
    compression: zstd       # zstd, lz4 or none
    exclude: [""]           # topics not to record
    discovery_period_s: 0.5
    flush_period_s: 1.0     # make the bag durable this often: a killed recorder loses at most this much [s, wall]
    world: ""               # custom_data of metadata.yaml: bringup passes the run's world, controller and task
    controller: ""
    task: ""
