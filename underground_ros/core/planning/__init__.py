"""Planning for the safety controller: A* on the dilated voxel map, the sphere corridor, SCP."""
