"""Training and validation data: `detection.py` (samples from any label dataset, augmentation, letterboxing,
batching; merging and splitting datasets) and `segmentation.py` (DaSNet's masks and semantic maps on top)."""
