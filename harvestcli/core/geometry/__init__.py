"""Geometry on NumPy arrays: SE(3) transforms and quaternions (`transforms`, scipy's `Rotation` imported inside
the functions that need it), camera projection (`camera`), depth-to-colour registration (`registration`).
Never imports torch/open3d. The octree is the build-octree stage's (`core/octree/`)."""
