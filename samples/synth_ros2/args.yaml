frames: 4
seed: 0
format: ros2
size: 320x240
distance: 0.4-1.0
occlusion: medium
