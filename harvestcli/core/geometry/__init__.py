"""Geometry on NumPy arrays: SE(3) transforms, camera projection, point clouds. Never imports torch/open3d."""
