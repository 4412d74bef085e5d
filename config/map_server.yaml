# Map server node (underground_ros/ros/nodes/map_server.py).
/**:
  ros__parameters:
    use_sim_time: true
    world: chamber        # block, pillars, tunnels, chamber, or a mesh / point-cloud path
    resolution: 0.2       # voxel edge [m] (the worlds' default)
    free_point: ""        # scans only: "X Y Z" in the file's frame; "" = automatic
    up_axis: z            # scans only: z, or y for Blender/OBJ exports
    use_cache: true
    cloud_stride: 1       # every n-th surface point on /map/cloud
    cloud_topic: ""       # build the map from the first PointCloud2 on this topic (map frame) instead of `world`
