"""Drawing results on images (OpenCV): detection boxes with scores, for overlays and reports."""

from harvestcli.core.render.overlays import draw_detections, overlay_name, write_overlay

__all__ = ["draw_detections", "overlay_name", "write_overlay"]
