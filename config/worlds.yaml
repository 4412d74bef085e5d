# Recipes of the paper's four worlds (Figure 2), ROS 2 params-file layout so nodes can load it
# with --params-file; the core reads the `worlds` section (underground_ros/core/worlds/).
# Everything is in metres in the map frame (z up). Geometry depends only on these numbers, never
# on the voxel resolution. Polylines are stored flat (ROS parameters cannot nest lists): the
# vertex count of each line, then all (x, y) pairs concatenated. Field docs: the *Recipe classes.
/**:
  ros__parameters:
    worlds:
      block:                        # Fig. 2a: 14 m cube suspended in an enclosed 30 m cube
        size_m: 30.0                # free cube spans [0, 30]^3
        obstacle_m: 14.0            # free volume 27000 - 2744 = 24256 m^3
        margin_m: 1.0               # solid rock around the free cube
      pillars:                      # Fig. 2b: 23 floor-to-ceiling pillars, 2 m diameter, in a 30 m cube
        seed: 2
        size_m: 30.0
        count: 23
        diameter_m: 2.0
        min_spacing_m: 4.0          # centre to centre: gaps of at least 2 m
        wall_clearance_m: 3.0       # pillar centre to side wall
        margin_m: 1.0
        max_tries: 100000
      tunnels:                      # Fig. 2c (SubT Final Section 6): 31 x 59 x 4 m, 536 m^3
        seed: 6
        drift_points: [6, 4]        # a main shaft along y and a cross-cut along x (4-way junction)
        drift_xy_m: [9.0, 1.3, 8.0, 14.0, 8.6, 26.0, 10.0, 38.0, 9.2, 48.0, 9.6, 57.7,
                     1.3, 37.2, 10.0, 38.0, 19.0, 39.2, 29.7, 36.6]
        width_m: 2.5                # concrete sections (square profile)
        jagged_extra_width_m: 0.4   # natural sections are wider, arched and rough
        height_m: 2.6
        floor_rise_m: 0.7           # floor rises from south to north
        floor_undulation_m: 0.2     # one sigma
        floor_undulation_cell_m: 12.0
        jagged_amplitude_m: 0.22    # one sigma rock-surface displacement in natural sections
        jagged_max_narrowing_m: 0.25
        jagged_cell_m: 2.4
        roughness_cell_m: 10.0      # length scale of the jagged / concrete alternation
        jagged_fraction: 0.55
        smooth_corner_m: 0.15
        jagged_corner_m: 1.0
        rubble_piles: 6
        barrels: 9
        barrel_radius_m: 0.3
        barrel_height_m: 0.9
        margin_m: 1.0
      chamber:                      # Fig. 2d (SubT Final Sections 4-5): 41 x 62 x 11 m, 11492 m^3
        seed: 52
        cavern_centre_m: [23.5, 30.5]
        cavern_radii_m: [17.5, 21.5]
        footprint_exponent: 3.0     # superellipse: 2 = ellipse
        cavern_wall_height_m: 5.0
        cavern_dome_rise_m: 4.3
        gallery_centre_m: [21.0, 52.0]   # the elevated area at the north end
        gallery_radii_m: [13.0, 8.5]
        gallery_floor_m: 3.5        # shelf height above the cavern floor
        gallery_wall_height_m: 2.5
        gallery_dome_rise_m: 3.6
        blend_m: 2.5
        ramp_start_m: [29.5, 23.0]  # foot of the ramp on the cavern floor
        ramp_end_m: [26.0, 50.0]    # top of the ramp, at shelf height
        ramp_width_m: 4.0
        ramp_flank_slope: 0.8
        shaft_points: [3, 4]        # two blind mineshafts leading off the cavern floor (south, west)
        shaft_xy_m: [17.0, 14.0, 17.3, 1.6, 3.0, 1.3, 11.0, 28.0, 2.0, 28.4, 1.6, 42.0, 2.1, 54.0]
        shaft_width_m: 2.5          # the shafts' section and walls are the tunnels' (same values)
        shaft_jagged_extra_width_m: 0.4
        shaft_height_m: 2.6
        shaft_smooth_corner_m: 0.15
        shaft_jagged_corner_m: 1.0
        shaft_jagged_amplitude_m: 0.22
        shaft_jagged_max_narrowing_m: 0.25
        shaft_jagged_cell_m: 2.4
        shaft_roughness_cell_m: 10.0
        shaft_jagged_fraction: 0.55
        floor_undulation_m: 0.15
        floor_undulation_cell_m: 8.0
        shape_amplitude_m: 1.4      # one sigma large-scale wall displacement
        dome_shape_fraction: 0.4
        shape_cell_m: 9.0
        rough_amplitude_m: 0.25     # one sigma jagged roughness
        rough_cell_m: 2.2
        rough_max_narrowing_m: 0.3
        rubble_piles: 6
        rubble_spacing_m: 6.0
        margin_m: 1.0
