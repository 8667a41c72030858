"""Trajectory evaluation (alignment, ATE, RPE, KITTI segment errors) and figures."""
