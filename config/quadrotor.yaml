# The Appendix model's constants (the defaults of docs/DESIGN.md, "Frames and units"). ROS 2 params-file layout so every node
# can load this file with --params-file; the core reads the `quadrotor` section.
/**:
  ros__parameters:
    quadrotor:
      mass: 1.0                # m [kg]
      thrust_coefficient: 1.0  # k [N per unit command]; hover at u = m g / (4 k) = 2.4525
      radius: 0.25             # r [m]: collision radius and torque arm
      inertia_x: 0.05          # [kg m^2]
      inertia_y: 0.05          # [kg m^2]
      inertia_z: 0.1           # [kg m^2]
      yaw_drag: 0.05           # b [N m per squared command]
      gravity: 9.81            # g [m/s^2], +z of the NED core frame
      dt: 0.025                # [s], 40 Hz
      u_min: 0.0
      u_max: 4.0
