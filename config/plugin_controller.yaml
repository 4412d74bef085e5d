# The generic node that runs a controller from another package (underground_ros/ros/nodes/
# plugin_controller.py; plugins: underground_ros/core/control/plugins.py). bringup passes
# --controller's name and --seed.
/**:
  ros__parameters:
    use_sim_time: true
    controller: ""      # the plugin's name (its entry point in the group underground_ros.controllers)
    seed: 0             # the run's seed, given to the plugin's build
    torch_threads: 0    # torch intra-op threads (0 = torch's default)
