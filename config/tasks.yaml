# How the stored task sets in maps/tasks/ are drawn (docs/DESIGN.md "Task and metrics").
/**:
  ros__parameters:
    tasks:
      count: 100
      seed: 0
      min_separation_m: 25.0   # start and goal strictly farther apart [m]
      clearance_radii: 2.0     # clearance of start and goal, in vehicle radii (2r = 0.5 m)
      resolution: 0.2          # map resolution the tasks are drawn on [m]
