frames: 4
seed: 0
format: folder
size: 320x240
distance: 0.4-1.0
occlusion: medium
