# A signed distance field on a regular grid (/map/sdf).
#
# Voxel (i, j, k) has its centre at origin + resolution * (i, j, k) in header.frame_id (map: x
# forward, y left, z up, REP-103). data holds size_x * size_y * size_z distances [m] from the voxel
# centre to the nearest rock surface, positive in free space and negative inside rock, with x
# varying fastest: the voxel (i, j, k) is data[i + size_x * (j + size_y * k)].

std_msgs/Header header
geometry_msgs/Point origin    # centre of voxel (0, 0, 0) [m]
float64 resolution            # voxel edge length [m]
uint32 size_x
uint32 size_y
uint32 size_z
float32[] data                # [m]
