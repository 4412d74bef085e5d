# The failsafe hover hold (underground_ros/core/control/failsafe.py; not in the paper): an LQR
# about hover that holds attitude and position where the vehicle stops braking straight ahead
# from where it engaged. It flies the supervisor's hover mode and the realtime simulator's steps
# without a fresh command; bag analysis replays it.
/**:
  ros__parameters:
    failsafe:
      position_weight: 1.0    # Q on x, y, z [1/m^2]
      attitude_weight: 2.0    # Q on yaw, pitch, roll [1/rad^2]
      velocity_weight: 1.0    # Q on the velocity [s^2/m^2]
      rate_weight: 0.2        # Q on the body rates [s^2/rad^2]
      control_weight: 20.0    # R on each rotor's deviation from hover: large, so the hold is gentle
      brake_deceleration: 4.0 # hold where braking straight ahead at this rate stops [m/s^2] (0: where it engaged)
