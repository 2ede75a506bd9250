"""Losses: `detection.py` (YOLOv3 with the thesis's focal objectness) and `segmentation.py` (DaSNet's terms)."""
