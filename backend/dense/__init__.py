"""Dense maps: TSDF fusion of depth along optimised poses (open3d), voxel volumes of detector
scores (3-D objects), PLY files, and their evaluation against exact truth."""
